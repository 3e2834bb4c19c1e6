"""The physics engine layer of the stability-driven refinement (paper Sec. 3.2): the scene, its
MJCF, the backends behind one contract (``backend.py``) and the rollout readouts. The cost and
the sampler live in :mod:`hoe_train.refine`.

    from hoe_train.physics import make_backend, scene_from_state
    scene = scene_from_state(beta, theta, phi, mesh=object_mesh, mass=0.05)
    result = make_backend("mujoco").rollout([scene], vartheta, translation, steps=120)

``scene_from_state(..., links="mesh")`` (or ``with_link_meshes(scene)``) gives the paper's
Table 3 ablation "w/o Ellipsoids": the hand links collide with mesh segments.

Every name here is imported on first use (``lazy_loader``), and the backends import their
engines (mujoco, mujoco-warp, warp) on first use, so importing this package stays light.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "backend": ["Backend", "CapacityError", "backend_names", "make_backend",
                    "register_backend"],
        "config": ["PhysicsConfig", "PhysicalBounds", "BOUNDS"],
        "link_meshes": ["with_link_meshes"],
        "rollout": ["RolloutResult", "ContactRecord", "contact_table", "contact_points"],
        "scene": [
            "ObjectBody", "Scene", "object_from_ellipsoid", "object_from_mesh", "scene_from_state",
        ],
        "backend_mujoco": ["MujocoBackend"],
        "backend_warp": ["WarpBackend"],
        "backend_pybullet": ["PybulletBackend"],
    },
)
