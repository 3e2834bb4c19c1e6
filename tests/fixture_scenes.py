"""hoe-refine input scenes for the sampler's tests: synthetic grasps of the CBF cube C1."""

import json

import torch

from hoe_train.data.grasps import sample_grasps
from hoe_train.data.objects import catalogue


def grasp_states(path, n_mesh: int, seed: int, *, ellipsoid_at: int, ellipsoid_from: int):
    """Write a hoe-refine JSON of ``n_mesh`` mesh grasps of C1 (``grasp0``...) plus one scene
    whose object is the ellipsoid phi describes (``ellipsoid``, the hand of grasp
    ``ellipsoid_from``) inserted at position ``ellipsoid_at``; returns ``path``."""
    spec = {s.id: s for s in catalogue()}["C1"]
    g = sample_grasps(torch.tensor([spec.size] * n_mesh, dtype=torch.float64),
                      generator=torch.Generator().manual_seed(seed))
    scenes = [dict(name=f"grasp{i}", beta=g.beta[i].tolist(), theta=g.theta[i].tolist(),
                   phi=g.phi[i].tolist(),
                   object=dict(mesh="catalogue:C1", mass=spec.mass, friction=spec.friction,
                               rotation=g.object_rotation[i].tolist(),
                               position=g.object_centre[i].tolist()))
              for i in range(n_mesh)]
    k = ellipsoid_from
    scenes.insert(ellipsoid_at, dict(name="ellipsoid", beta=g.beta[k].tolist(),
                                     theta=g.theta[k].tolist(), phi=g.phi[k].tolist()))
    path.write_text(json.dumps({"scenes": scenes}))
    return path
