"""Ellipsoids to watertight meshes (paper "Mesh conversion", Eq. 3): both methods, hulls, mask."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hoe_train.geometry import ellipsoid_implicit, ellipsoid_local, meshing
from hoe_train.geometry.meshing import ellipsoid_manifold, ellipsoids_to_mesh

METHODS = ["manifold", "marching_cubes"]
# Settings for the volume tests. Both discretisations sit inside the true surface: inscribed
# geodesic spheres lose 0.25 % at 96 segments; marching cubes at min(r) / 8 lose ~0.3 %.
FINE = {"manifold": {"segments": 96}, "marching_cubes": {}}


def _fine(method, r):
    kw = dict(FINE[method])
    if method == "marching_cubes":
        kw["voxel"] = float(np.min(r)) / 8
    return kw


def _analytic(r):
    return float((4.0 / 3.0 * math.pi * np.prod(r, axis=-1)).sum())


def _random(seed, centres):
    rng = np.random.default_rng(seed)
    c = np.asarray(centres, dtype=np.float64)
    r = rng.uniform(0.006, 0.02, (len(c), 3))
    return c, r, Rotation.random(len(c), random_state=seed).as_matrix()


def _hand():
    """16 overlapping ellipsoids, a palm and five 3-link fingers, plus one hull pair per link."""
    c, r, R, pairs = [[0.0, 0.0, 0.0]], [[0.04, 0.045, 0.012]], [np.eye(3)], []
    for f, x in enumerate([-0.03, -0.01, 0.01, 0.03, 0.045]):
        tilt = Rotation.from_euler("z", -0.6 if f == 4 else 0.05 * f).as_matrix()
        y, parent = 0.04, 0
        for k, half in enumerate([0.022, 0.016, 0.012]):
            c.append(np.array([x, 0.0, 0.0]) + tilt @ np.array([0.0, y + half, 0.0]))
            r.append([0.009 - 0.001 * k, half, 0.008 - 0.001 * k])
            R.append(tilt)
            pairs.append((parent, len(c) - 1))
            parent, y = len(c) - 1, y + 1.9 * half
    return np.array(c), np.array(r), np.array(R), pairs


def _assert_closed(mesh):
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("with_hulls", [False, True])
def test_hand_mesh_is_watertight(method, with_hulls):
    c, r, R, pairs = _hand()
    mesh = ellipsoids_to_mesh(c, r, R, method=method, hull_pairs=pairs if with_hulls else None)
    _assert_closed(mesh)
    if with_hulls:
        assert mesh.body_count == 1  # hulls join every link to its parent; no stray slivers
        assert mesh.volume > ellipsoids_to_mesh(c, r, R, method=method).volume
    else:
        assert mesh.volume < _analytic(r)  # the fingers overlap the palm and each other


def test_marching_cubes_grid_aligned_sphere_is_watertight():
    # Surface points exactly on grid nodes (r = 4 voxels, centre on a node) used to produce
    # zero-area triangles and edges shared by four faces.
    c = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0]])
    r = np.array([[0.01, 0.01, 0.01], [0.01, 0.02, 0.01]])
    for voxel in (None, 0.001, 0.0005):
        mesh = ellipsoids_to_mesh(c, r, np.stack([np.eye(3)] * 2), method="marching_cubes",
                                  voxel=voxel)
        _assert_closed(mesh)


def test_marching_cubes_vertices_lie_on_the_surface():
    # Interpolating (sqrt(q) - 1) min(r) rather than Eq. 1's q - 1 halves the mean vertex error
    # at the default voxel (bound: 1.3 % vs 2.5 % of a voxel here).
    c, r, R = _random(5, [[0.0, 0.0, 0.0]])
    r = np.array([[0.01, 0.015, 0.022]])
    mesh = ellipsoids_to_mesh(c, r, R, method="marching_cubes", voxel=0.0025)
    u = ellipsoid_local(torch.tensor(mesh.vertices), *(torch.tensor(a[0]) for a in (c, r, R)))
    off = (u.norm(dim=-1) - 1.0).abs() * r.max()  # >= the distance to the surface [m]
    assert off.mean() < 0.018 * 0.0025
    assert off.max() < 0.1 * 0.0025


def test_default_voxel_is_coarsened_to_the_cell_cap(monkeypatch):
    c, r, R = _random(6, [[0.0, 0.0, 0.0], [0.05, 0.04, 0.03]])
    fine = ellipsoids_to_mesh(c, r, R, method="marching_cubes")
    monkeypatch.setattr(meshing, "_DEFAULT_MAX_CELLS", 10_000)
    capped = ellipsoids_to_mesh(c, r, R, method="marching_cubes")
    _assert_closed(capped)
    assert len(capped.faces) < 0.6 * len(fine.faces)
    assert capped.volume == pytest.approx(_analytic(r), rel=0.15)
    with pytest.raises(ValueError, match="voxel"):
        ellipsoids_to_mesh(c, r, R, method="marching_cubes", voxel=0.2)


@pytest.mark.parametrize("method", METHODS)
def test_disjoint_volume_matches_analytic(method):
    c, r, R = _random(1, [[0, 0, 0], [0.06, 0, 0], [0, 0.06, 0], [0.06, 0.06, 0.01]])
    # torch float32 input is accepted as well as numpy float64
    args = (torch.tensor(c, dtype=torch.float32), torch.tensor(r, dtype=torch.float32),
            torch.tensor(R, dtype=torch.float32))
    mesh = ellipsoids_to_mesh(*args, method=method, **_fine(method, r))
    _assert_closed(mesh)
    assert mesh.body_count == 4
    assert mesh.volume == pytest.approx(_analytic(r), rel=0.01)


def test_overlapping_union_volume_and_methods_agree():
    c, r, R = _random(2, [[0, 0, 0], [0.012, 0.004, 0], [0.0, 0.014, 0.006]])
    vols = {}
    for method in METHODS:
        mesh = ellipsoids_to_mesh(c, r, R, method=method, **_fine(method, r))
        _assert_closed(mesh)
        vols[method] = mesh.volume
        single = (4.0 / 3.0 * math.pi * np.prod(r, axis=-1)).max()
        assert single < mesh.volume < 0.98 * _analytic(r)
    assert vols["marching_cubes"] == pytest.approx(vols["manifold"], rel=0.02)


@pytest.mark.parametrize("method", METHODS)
def test_hull_pairs_add_volume_and_stay_watertight(method):
    c = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.05, 0.0]])
    r = np.array([[0.012, 0.008, 0.008], [0.012, 0.008, 0.008], [0.01, 0.01, 0.01]])
    R = np.stack([np.eye(3)] * 3)
    base = ellipsoids_to_mesh(c, r, R, method=method)
    hulled = ellipsoids_to_mesh(c, r, R, method=method, hull_pairs=[(0, 1)])
    _assert_closed(hulled)
    assert base.body_count == 3 and hulled.body_count == 2  # 0 and 1 joined, 2 untouched
    # The hull adds at least the gap between the two: a 6 mm long, ~16 mm wide elliptic prism.
    assert hulled.volume > base.volume + 0.8 * math.pi * 0.008 * 0.008 * 0.006


@pytest.mark.parametrize("method", METHODS)
def test_mask_selects_ellipsoids_and_skips_their_pairs(method):
    c, r, R = _random(3, [[0, 0, 0], [0.06, 0, 0], [0, 0.06, 0]])
    mask = np.array([True, False, True])
    sub = ellipsoids_to_mesh(c, r, R, method=method, mask=mask, hull_pairs=[(0, 1)])
    ref = ellipsoids_to_mesh(c[mask], r[mask], R[mask], method=method)
    assert sub.body_count == 2
    assert sub.volume == pytest.approx(ref.volume, rel=1e-9)
    both = ellipsoids_to_mesh(c, r, R, method=method, mask=mask, hull_pairs=[(0, 2)])
    assert both.body_count == 1


def test_ellipsoid_manifold_vertices_lie_on_the_ellipsoid():
    c, r, R = _random(4, [[0.01, -0.02, 0.03]])
    m = ellipsoid_manifold(c[0], r[0], R[0], segments=32).to_mesh64()
    x = torch.tensor(np.asarray(m.vert_properties)[:, :3])
    e = ellipsoid_implicit(x, *(torch.tensor(a[0]) for a in (c, r, R)))
    assert e.abs().max() < 1e-9


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"centres": np.zeros((2, 2))}, "centres"),
        ({"radii": np.ones((3, 3)) * 0.01}, "radii"),
        ({"rotations": np.stack([np.eye(3)] * 2)[:, :2]}, "rotations"),
        ({"radii": np.array([[0.01, 0.0, 0.01], [0.01, 0.01, 0.01]])}, "radii must be positive"),
        ({"method": "voxels"}, "method"),
        ({"mask": np.array([1, 0])}, "mask"),
        ({"mask": np.array([False, False])}, "mask"),
        ({"hull_pairs": [(0, 2)]}, "hull_pairs"),
        ({"hull_pairs": [(0, 1, 1)]}, "hull_pairs"),
        ({"method": "marching_cubes", "voxel": -1.0}, "voxel"),
        ({"segments": 2}, "segments"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs, message):
    args = {"centres": np.array([[0.0, 0, 0], [0.05, 0, 0]]), "radii": np.full((2, 3), 0.01),
            "rotations": np.stack([np.eye(3)] * 2)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        ellipsoids_to_mesh(args.pop("centres"), args.pop("radii"), args.pop("rotations"), **args)
