"""Stability-driven contact recovery (paper Sec. 3.2): the physics scene, backends, the stability
cost and the iterative sampler.

    from hoe_train.physics import MujocoBackend, SamplerConfig, refine, scene_from_state
    scene = scene_from_state(beta, theta, phi, mesh=object_mesh, mass=0.05)
    (result,) = refine([scene], MujocoBackend(), SamplerConfig())

``scene_from_state(..., links="mesh")`` (or ``with_link_meshes(scene)``) gives the paper's
Table 3 ablation "w/o Ellipsoids": the hand links collide with mesh segments.

Every name here is imported on first use (``lazy_loader``), and the backends import their
engines (mujoco, mujoco-warp, warp) on first use, so importing this package stays light.
"""

import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "config": ["CostConfig", "PhysicsConfig", "SamplerConfig"],
        "cost": ["StabilityCost", "stability_cost"],
        "link_meshes": ["with_link_meshes"],
        "rollout": ["RolloutResult"],
        "sampler": ["RefineResult", "refine"],
        "scene": [
            "ObjectBody", "Scene", "object_from_ellipsoid", "object_from_mesh", "scene_from_state",
        ],
        "backend_mujoco": ["MujocoBackend"],
        "backend_warp": ["WarpBackend"],
    },
)
