"""Evaluation metrics.

- ``contact``: hand-object max penetration and intersection volume, exact and peer-compatible
  (Hasson's surface voxels, CPF's nearest vertex), on meshes [m] and on ellipsoid scenes;
  reports in mm and cm3.
- ``pose``: state errors of the paper's Table 1: MPJPE of the 21 joints (absolute and
  root-relative) [mm], mask IoU and the visible masks of an ellipsoid state, the object's MPVPE
  [mm] with the ellipsoid's axis ambiguity resolved; NaN-safe per-sample values and summaries.
- ``simulation``: Hasson's simulation displacement [mm, cm] on the sampler's MuJoCo engine
  ("Disp. (T=120)") and the paper's stability cost of an estimate (Table 2). MuJoCo is
  imported on first use.
- ``hasson``: "Disp. (Hasson)", the same displacement [m] under obman_train's own protocol on
  PyBullet (35 steps, static hand mesh, 1 kg V-HACD object); the ``hasson`` extra, imported on
  first use.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "contact": [
            "ContactGeometry", "contact_geometry", "intersection_volume",
            "intersection_volume_voxels", "max_penetration", "scene_contact_geometry",
        ],
        "hasson": [
            "HassonSimulation", "hasson_displacement", "hasson_simulation", "require_pybullet",
        ],
        "pose": [
            "ROOT_MIDDLE_MCP", "ROOT_WRIST", "MetricSummary", "align_reference_mesh", "mask_iou",
            "mpjpe_mm", "mpvpe_mm", "state_masks", "summarise",
        ],
        "simulation": [
            "HASSON_STEPS", "PAPER_STEPS", "SimulationDisplacement", "simulation_displacement",
            "state_stability_cost",
        ],
    },
)
