"""Stability-driven contact recovery (paper Sec. 3.2): the physics scene, backends, the stability
cost and the iterative sampler.

    from hoe_train.physics import MujocoBackend, SamplerConfig, refine, scene_from_state
    scene = scene_from_state(beta, theta, phi, mesh=object_mesh, mass=0.05)
    (result,) = refine([scene], MujocoBackend(), SamplerConfig())

``scene_from_state(..., links="mesh")`` (or ``with_link_meshes(scene)``) gives the paper's
Table 3 ablation "w/o Ellipsoids": the hand links collide with mesh segments.

The backends import their engines (mujoco, mujoco-warp, warp) on first use, so importing this
package stays light.
"""

from __future__ import annotations

from .config import CostConfig, PhysicsConfig, SamplerConfig
from .cost import StabilityCost, stability_cost
from .link_meshes import with_link_meshes
from .rollout import RolloutResult
from .sampler import RefineResult, refine
from .scene import ObjectBody, Scene, object_from_ellipsoid, object_from_mesh, scene_from_state

__all__ = ["CostConfig", "PhysicsConfig", "SamplerConfig", "StabilityCost", "stability_cost",
           "RolloutResult", "RefineResult", "refine", "ObjectBody", "Scene",
           "object_from_ellipsoid", "object_from_mesh", "scene_from_state", "with_link_meshes",
           "MujocoBackend", "WarpBackend"]


def __getattr__(name: str):
    if name == "MujocoBackend":
        from .backend_mujoco import MujocoBackend

        return MujocoBackend
    if name == "WarpBackend":
        from .backend_warp import WarpBackend

        return WarpBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
