"""Collision shapes of object meshes: hull for convex ones, V-HACD parts for concave ones."""

import numpy as np
import pytest
import torch
import trimesh

from hoe_train.geometry.sphere import sphere_directions
from hoe_train.hand.model import HandModel
from hoe_train.physics.backend_mujoco import MujocoBackend
from hoe_train.physics.config import PhysicsConfig
from hoe_train.physics.decompose import collision_parts, concavity
from hoe_train.physics.scene import object_from_mesh, scene_from_state
from hoe_train.refine.io import InputError, load_scenes


def _shell(inner: np.ndarray, wall: float) -> trimesh.Trimesh:
    """An open-topped box shell (a bin) with walls ``wall`` [m] thick around a cavity of
    extents ``inner`` [m] centred at the origin; the opening faces +z."""
    outer = trimesh.creation.box(inner + 2 * wall)
    hole = trimesh.creation.box(inner + np.array([0.0, 0.0, 2 * wall]))
    hole.apply_translation([0.0, 0.0, wall])  # through the top wall, not the bottom
    return outer.difference(hole, engine="manifold")


@pytest.fixture(scope="module")
def hand():
    """The flat default hand's surface box [m] in the palm frame (its scene frame)."""
    st = HandModel().double()(torch.ones(1, 16, 3, dtype=torch.float64),
                              torch.zeros(1, 16, 3, dtype=torch.float64))
    u = sphere_directions(64, dtype=torch.float64)
    pts = (st.centres[0, 1:, None] + (u * st.radii[0, 1:, None])
           @ st.rotations[0, 1:].transpose(-1, -2)).reshape(-1, 3).numpy()
    return pts.min(0), pts.max(0)


@pytest.fixture(scope="module")
def bin_mesh(hand):
    lo, hi = hand
    return _shell(hi - lo + 0.06, 0.04)  # 3 cm of air around the hand on every side


def test_convex_meshes_keep_their_hull():
    for mesh in (trimesh.creation.box([0.05, 0.03, 0.02]), trimesh.creation.icosphere(3, 0.03),
                 trimesh.creation.cylinder(radius=0.02, height=0.08, sections=64)):
        assert concavity(mesh) < 1e-6
        parts = collision_parts(mesh)
        assert len(parts) == 1 and np.array_equal(parts[0], mesh.vertices)


def test_concave_mesh_is_decomposed_and_cached(bin_mesh):
    assert concavity(bin_mesh) > 0.5
    parts = collision_parts(bin_mesh)
    assert 2 <= len(parts) <= 16
    hulls = [trimesh.convex.convex_hull(p) for p in parts]
    total = sum(h.volume for h in hulls)
    # The parts cover the walls, not the cavity: close to the solid's volume, far from the hull's.
    assert 0.9 * bin_mesh.volume < total < 1.6 * bin_mesh.volume < bin_mesh.convex_hull.volume
    lo, hi = bin_mesh.bounds
    assert all((p >= lo - 1e-3).all() and (p <= hi + 1e-3).all() for p in parts)
    assert collision_parts(bin_mesh) is parts  # cached: decomposed once per mesh
    assert len(collision_parts(bin_mesh, "hull")) == 1


def test_the_hand_inside_a_bin_touches_only_its_hull(hand, bin_mesh):
    """A flat hand inside a bin, clear of its walls: colliding with the hull buries the hand in
    a solid block (contacts at the first step), with the decomposition nothing touches. Mass
    and inertia are the solid's either way."""
    lo, hi = hand
    centre = (lo + hi) / 2  # the bin's cavity around the hand
    cfg = PhysicsConfig(gravity=(0.0, 0.0, 0.0))
    backend = MujocoBackend(cfg, threads=1)
    objs = {mode: object_from_mesh(bin_mesh, np.eye(3), centre, collision=mode, name="bin")
            for mode in ("hull", "auto")}
    assert len(objs["hull"].parts) == 1 and len(objs["auto"].parts) > 1
    assert objs["auto"].mass == objs["hull"].mass
    assert np.allclose(objs["auto"].inertia, objs["hull"].inertia)
    contacts = {}
    for mode, obj in objs.items():
        scene = scene_from_state(np.ones((16, 3)), np.zeros((16, 3)), obj=obj, name=mode)
        r = backend.rollout([scene], scene.vartheta[None], np.zeros((1, 3)), 2)
        contacts[mode] = int(r.contacts[0, 0])
    backend.close()
    assert contacts["hull"] > 0 and contacts["auto"] == 0


def test_bad_collision_modes_are_named(bin_mesh, tmp_path):
    with pytest.raises(ValueError, match="object 'bin': collision must be one of auto, hull, "
                                         "decompose, got 'convex'"):
        object_from_mesh(bin_mesh, np.eye(3), np.zeros(3), collision="convex", name="bin")
    with pytest.raises(ValueError, match="max_parts must be >= 1"):
        collision_parts(bin_mesh, "decompose", max_parts=0)
    (tmp_path / "s.json").write_text("[]")
    with pytest.raises(InputError, match="object_mode must be one of mesh, hull, decompose, "
                                         "ellipsoid, got 'solid'"):
        load_scenes(tmp_path / "s.json", object_mode="solid")
