"""Physics for evaluation: the physics scene of each estimate, and the contact-quality metrics of
the paper's Tables 1-3 (Max Pene., Inter., Disp., SC.).

Scenes (paper "Scene initialization"): the palm centre is the scene origin, camera axes. The
object is the sample's reference mesh (``object_mesh``: ``catalogue:ID`` or a mesh file) posed
by the estimate (for a network estimate: aligned with its ellipsoid E_0 as MPVPE_O does,
:func:`~hoe_train.metrics.pose.align_reference_mesh`; for the ground truth: at
``object_rotation``, ``object_centre_3d``), or the estimate's ellipsoid itself where the sample
has no mesh or ``object="ellipsoid"``; mass and friction are the sample's ``object_physics``
where annotated, else density 500 kg/m^3 and the engine's default friction (paper Sec. 3.2).

Metrics always use the paper's full settings, whatever an ablation changed in the sampler: the
stability cost SC is C = C_S + C_R of Eqs. 5-6 with every term, T = 120; "Disp. (T=120)" is
Hasson's simulation displacement over T = 120 steps of 1/240 s on the sampler's engine (hand
fixed, :func:`~hoe_train.metrics.simulation.simulation_displacement`); Max Pene. and Inter. use
the ellipsoid hand converted to its convex-hull-smoothed mesh (paper Sec. 4.1) against the posed
object mesh, and so does "Disp. (Hasson)", obman_train's own protocol on PyBullet (35 steps,
1 kg, friction 3: :func:`~hoe_train.metrics.hasson.hasson_displacement`; the ``hasson`` extra).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from ..physics.decompose import COLLISION

if TYPE_CHECKING:
    from ..refine.config import RefineConfig

__all__ = ["scenes_of", "contact_metrics", "object_mesh_of",
           "posed_object_mesh"]

@lru_cache(maxsize=64)
def _reference_mesh(ref: str):
    from ..refine.io import load_object_mesh

    return load_object_mesh(ref, f"object_mesh {ref!r}")


def object_mesh_of(sample: dict):
    """The sample's reference mesh (trimesh, its own frame) or None when it names none."""
    ref = sample.get("object_mesh") or ""
    return _reference_mesh(ref) if ref else None


def _rigid_pose(sample: dict, est, i: int, gt) -> tuple[np.ndarray, np.ndarray]:
    """(R, p): the mesh-to-camera pose of the reference mesh under estimate row i (rigid, the
    MPVPE_O alignment), recovered from the images of the origin and the unit axes."""
    from ..metrics.pose import align_reference_mesh

    basis = np.vstack((np.zeros(3), np.eye(3)))
    posed = align_reference_mesh(
        basis, sample["object_rotation"][None].astype(np.float64),
        sample["object_centre_3d"][None].astype(np.float64),
        (gt.object_centre[i:i + 1], gt.object_radii[i:i + 1], gt.object_rotation[i:i + 1]),
        (est.object_centre[i:i + 1], est.object_radii[i:i + 1],
         est.object_rotation[i:i + 1]))[0]
    p = posed[0]
    return (posed[1:] - p).T, p


def _object_pose(sample: dict, est, i: int, gt, is_gt: bool):
    from ..data.schema import FLAGS

    if is_gt:
        return sample["object_rotation"].astype(np.float64), \
            sample["object_centre_3d"].astype(np.float64)
    if gt is None or not gt.ok[i] or not sample["has"][FLAGS.index("object_pose")]:
        return None
    return _rigid_pose(sample, est, i, gt)


def scenes_of(est, samples: list[dict], settings: RefineConfig, *, gt=None,
              is_gt: bool = False) -> tuple[list, list[str]]:
    """The physics scene of each estimate row (None where not ok) and the reasons rows were
    left out. gt: the ground-truth :class:`Estimates` of the same samples (places the
    reference mesh under a network estimate); is_gt: ``est`` *is* the ground truth."""
    from ..data.schema import FLAGS
    from ..physics.scene import object_from_ellipsoid, object_from_mesh, scene_from_state

    scenes, skipped = [], []
    for i, s in enumerate(samples):
        sid = s["sample_id"]
        if not est.ok[i]:
            scenes.append(None)
            skipped.append(f"{sid}: no estimate")
            continue
        phys = bool(s["has"][FLAGS.index("object_physics")])
        mass = float(s["object_mass"]) if phys else None
        friction = float(s["object_friction"]) if phys else None
        mesh = object_mesh_of(s) if settings.object != "ellipsoid" else None
        pose = _object_pose(s, est, i, gt, is_gt) if mesh is not None else None
        try:
            if pose is not None:
                obj = object_from_mesh(mesh, pose[0], pose[1] - est.palm[i], mass=mass,
                                       friction=friction, collision=COLLISION[settings.object],
                                       name=s["object_id"] or sid)
            else:
                obj = object_from_ellipsoid(est.object_radii[i], est.object_rotation[i],
                                            est.object_centre[i] - est.palm[i], mass=mass,
                                            friction=friction, name=s["object_id"] or sid)
            kw = {} if settings.links == "ellipsoid" else {"links": settings.links}
            scenes.append(scene_from_state(est.beta[i], est.theta[i], obj=obj,
                                           dof=settings.dof, name=sid, **kw))
        except ValueError as exc:
            scenes.append(None)
            skipped.append(f"{sid}: {exc}")
    return scenes, skipped


def posed_object_mesh(sample: dict, est, i: int, gt=None, is_gt: bool = False):
    """The sample's reference mesh posed by estimate row i (camera frame, trimesh), or None
    where the sample names no mesh or the pose cannot be recovered (see :func:`scenes_of`)."""
    import trimesh

    mesh = object_mesh_of(sample)
    pose = _object_pose(sample, est, i, gt, is_gt) if mesh is not None else None
    if pose is None:
        return None
    return trimesh.Trimesh(mesh.vertices @ pose[0].T + pose[1], mesh.faces, process=False)


def _object_trimesh(sample: dict, est, i: int, gt, is_gt: bool, segments: int):
    from ..hand.mesh import object_mesh
    from .estimates import state_of

    posed = posed_object_mesh(sample, est, i, gt, is_gt)
    return posed if posed is not None else object_mesh(state_of(est, [i]), 0, segments=segments)


def contact_metrics(est, samples: list[dict], scenes: list, *, gt=None, is_gt: bool = False,
                    backend=None, segments: int = 32, simulate: bool = True,
                    hasson: bool = True) -> dict:
    """Per-sample contact quality (arrays (B,), NaN where a row has no estimate or scene):
    ``max_penetration_mm``, ``intersection_volume_cm3`` (exact), ``intersection_volume_hasson_cm3``
    (5 mm surface voxels, for published tables), and with ``simulate``: ``displacement_mm``
    ("Disp. (T=120)") and ``stability_cost`` (C of Eqs. 5-6, every term, T = 120) on
    ``backend`` (default MuJoCo C), and ``displacement_hasson_mm`` ("Disp. (Hasson)", PyBullet,
    on the meshes of Max Pene. and Inter.; all NaN without ``hasson``; ImportError naming the
    extra where pybullet is missing). ``scenes``: :func:`scenes_of` of the same rows with the
    *paper's* link and DoF settings of the estimate."""
    from ..hand.mesh import hand_mesh
    from ..metrics.contact import contact_geometry
    from ..metrics.hasson import hasson_displacement, require_pybullet
    from ..metrics.simulation import simulation_displacement, state_stability_cost
    from .estimates import state_of

    n = len(est)
    keys = ["max_penetration_mm", "intersection_volume_cm3", "intersection_volume_hasson_cm3"]
    if simulate:
        keys += ["displacement_mm", "displacement_hasson_mm", "stability_cost"]
        if hasson:
            require_pybullet()  # before any work
    out = {k: np.full(n, np.nan) for k in keys}
    rows = [i for i in range(n) if est.ok[i]]
    if rows:
        state = state_of(est, rows)
        for j, i in enumerate(rows):
            hand = hand_mesh(state, j, smooth=True, segments=segments)
            obj = _object_trimesh(samples[i], est, i, gt, is_gt, segments)
            for k, v in contact_geometry(hand, obj).as_dict().items():
                out[k][i] = v
            if simulate and hasson:
                out["displacement_hasson_mm"][i] = 1e3 * hasson_displacement(
                    hand.vertices, hand.faces, obj.vertices, obj.faces)
    if simulate:
        sim = [i for i in range(n) if scenes[i] is not None]
        if sim:
            picked = [scenes[i] for i in sim]
            disp = simulation_displacement(picked, backend)
            cost = state_stability_cost(picked, backend)
            out["displacement_mm"][sim] = disp.displacement_mm
            out["stability_cost"][sim] = np.where(np.isfinite(cost.total), cost.total, np.nan)
    return out
