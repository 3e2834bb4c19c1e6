import math

import numpy as np
import pytest
import torch
import trimesh

from hoe_train.hand import HandModel
from hoe_train.hand.mesh import hand_mesh, object_mesh
from hoe_train.metrics import (
    ContactGeometry,
    contact_geometry,
    intersection_volume,
    intersection_volume_voxels,
    max_penetration,
    scene_contact_geometry,
)

R_BIG, R_SMALL = 0.03, 0.025  # [m]


def sphere(radius, centre=(0.0, 0.0, 0.0), subdivisions=5):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    s.apply_translation(centre)
    return s


def box(extents, centre, subdivide=0):
    b = trimesh.creation.box(extents=extents)
    for _ in range(subdivide):
        b = b.subdivide()
    b.apply_translation(centre)
    assert b.is_watertight
    return b


def lens_volume(R, r, d):
    """Closed-form volume of the intersection of two balls, radii R, r, centres d apart."""
    return math.pi * (R + r - d) ** 2 * (d * d + 2 * d * r - 3 * r * r + 2 * d * R + 6 * r * R
                                         - 3 * R * R) / (12 * d)


@pytest.mark.parametrize("d", [0.015, 0.03, 0.045])
def test_exact_volume_of_overlapping_spheres_is_the_lens(d):
    got = intersection_volume(sphere(R_BIG), sphere(R_SMALL, (d, 0.0, 0.0)))
    assert got == pytest.approx(lens_volume(R_BIG, R_SMALL, d), rel=0.01)


def test_exact_volume_disjoint_and_nested():
    big = sphere(R_BIG)
    assert intersection_volume(big, sphere(R_SMALL, (0.06, 0.0, 0.0))) == 0.0
    inner = sphere(0.01, (0.005, 0.0, 0.0))
    vol = intersection_volume(big, inner)
    assert vol == pytest.approx(inner.volume, rel=1e-5)
    assert vol == pytest.approx(4 / 3 * math.pi * 0.01**3, rel=0.01)
    assert intersection_volume(inner, big) == pytest.approx(vol)  # symmetric


@pytest.fixture(scope="module")
def half_sphere():
    """metrics.md's case: a 3 cm sphere penetrated 30 mm, i.e. a box "hand" whose face z = 0
    passes through the sphere's centre. An icosphere with subdivisions=4 reproduces metrics.md's
    figures to the voxel (34.125 / 7.541 / 58.878 cm3); 3 gives 34.1 / 7.3 / 58.4, 5 gives
    35.6 / 7.5 / 59.0: the surface count moves with the tessellation."""
    return box((0.2, 0.2, 0.2), (0.0, 0.0, -0.1)), sphere(0.03, subdivisions=4)


def test_hasson_surface_count_is_biased_as_documented(half_sphere):
    hand, obj = half_sphere
    true = 2 / 3 * math.pi * 0.03**3 * 1e6  # 56.5 cm3
    assert intersection_volume(hand, obj) * 1e6 == pytest.approx(true, rel=0.01)
    # Measured 34.125 cm3 (273 voxels), as in metrics.md. trimesh's grid starts at the sphere's
    # bounding-box corner, so one layer of voxel centres lies exactly on the face z = 0 and
    # contains() counts them outside; pushing the box 1 mm further adds that layer (40.1 cm3):
    # the count is a step function of the depth.
    v5 = intersection_volume_voxels(hand, obj) * 1e6
    assert v5 == pytest.approx(34.1, rel=0.25) and v5 < 45
    deeper = box((0.2, 0.2, 0.2), (0.0, 0.0, -0.099))
    assert intersection_volume_voxels(deeper, obj) * 1e6 == pytest.approx(40.125, rel=1e-6)


@pytest.mark.slow
def test_surface_count_vanishes_and_filled_count_converges_at_1mm(half_sphere):
    hand, obj = half_sphere
    true = 2 / 3 * math.pi * 0.03**3 * 1e6
    v5 = intersection_volume_voxels(hand, obj) * 1e6
    v1 = intersection_volume_voxels(hand, obj, pitch=0.001) * 1e6  # measured 7.541
    assert v1 == pytest.approx(7.5, rel=0.25) and v1 < 0.35 * v5
    filled = intersection_volume_voxels(hand, obj, pitch=0.001, fill=True) * 1e6  # 58.878
    assert filled == pytest.approx(true, rel=0.05) and filled > true  # surface voxels overhang


def test_filled_count_at_5mm_overcounts(half_sphere):
    hand, obj = half_sphere
    filled = intersection_volume_voxels(hand, obj, fill=True) * 1e6  # measured 67.25
    assert filled == pytest.approx(67.25, rel=0.05)


@pytest.fixture(scope="module")
def pushed_boxes():
    """A 4 cm hand box whose bottom face is 10 mm below the top face of a 10 cm object box."""
    obj = box((0.1, 0.1, 0.1), (0.0, 0.0, 0.0))
    hand = box((0.04, 0.04, 0.04), (0.0, 0.0, 0.06), subdivide=2)
    return hand, obj


def test_max_penetration_of_pushed_box(pushed_boxes):
    hand, obj = pushed_boxes
    assert max_penetration(hand, obj) == pytest.approx(0.010, abs=1e-6)
    clear = hand.copy().apply_translation((0.0, 0.0, 0.02))
    assert max_penetration(clear, obj) == 0.0
    assert max_penetration(clear, obj, method="cpf") == 0.0


def test_cpf_measures_to_the_nearest_object_vertex(pushed_boxes):
    hand, obj = pushed_boxes
    # The object box has only its 8 corners as vertices: the hand's bottom-face centre is 10 mm
    # under the surface but sqrt(50^2 + 50^2 + 10^2) = 71.4 mm from the nearest corner.
    cpf = max_penetration(hand, obj, method="cpf")
    assert cpf == pytest.approx(math.sqrt(0.05**2 + 0.05**2 + 0.01**2), abs=1e-6)
    # On a finely tessellated sphere the two agree to the vertex spacing (~1 mm here).
    ball = sphere(0.03)
    probe = sphere(0.01, (0.035, 0.0, 0.0), subdivisions=3)
    surf, near = max_penetration(probe, ball), max_penetration(probe, ball, method="cpf")
    assert surf == pytest.approx(0.005, abs=1e-4)
    assert surf <= near < surf + 1e-3


@pytest.fixture(scope="module")
def scenes():
    model = HandModel()
    beta, theta, phi = (x.double() for x in model.zeros(2))
    phi[0, 8] = 0.02  # 20 mm towards the palm (+z of the palm frame): a deep contact
    phi[1, 8] = -0.05  # 50 mm away from the palm: no contact
    with torch.no_grad():
        return model(beta, theta, phi)


def test_scene_contact_geometry_units_and_zeros(scenes):
    got = scene_contact_geometry(scenes, 0)
    assert isinstance(got, ContactGeometry)
    d = got.as_dict()
    assert set(d) == {"max_penetration_mm", "intersection_volume_cm3",
                      "intersection_volume_hasson_cm3"}
    # The palm's pole is 10 mm from the far side of a 30 mm thick object; the overlap of two
    # ellipsoids of ~250 cm3 (measured 9.99 mm, 66.6 cm3 exact, 38.5 cm3 Hasson).
    assert 8.0 < d["max_penetration_mm"] < 12.0
    assert 40.0 < d["intersection_volume_cm3"] < 100.0
    assert 0.0 < d["intersection_volume_hasson_cm3"] < d["intersection_volume_cm3"]
    far = scene_contact_geometry(scenes, 1)
    assert far == ContactGeometry(0.0, 0.0, 0.0)


def test_contact_geometry_matches_the_single_metrics(scenes):
    hand, obj = hand_mesh(scenes, 0, smooth=True), object_mesh(scenes, 0)
    got = contact_geometry(hand, obj)
    assert got.max_penetration_mm == pytest.approx(max_penetration(hand, obj) * 1e3)
    assert got.intersection_volume_cm3 == pytest.approx(intersection_volume(hand, obj) * 1e6)
    assert got.intersection_volume_hasson_cm3 == pytest.approx(
        intersection_volume_voxels(hand, obj, pitch=0.005) * 1e6)
    # smooth=False drops the finger hulls, which are far from this palm contact
    assert scene_contact_geometry(scenes, 0, smooth=False).intersection_volume_cm3 == (
        pytest.approx(got.intersection_volume_cm3, rel=1e-3))


def test_bad_inputs_raise_naming_the_argument():
    good = sphere(0.03, subdivisions=2)
    open_mesh = good.copy()
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 0)
    assert not open_mesh.is_watertight
    with pytest.raises(ValueError, match="hand must be a trimesh"):
        intersection_volume(np.zeros((4, 3)), good)
    with pytest.raises(ValueError, match="obj must be a trimesh"):
        max_penetration(good, "mesh")
    with pytest.raises(ValueError, match="obj mesh is not watertight"):
        intersection_volume(good, open_mesh)
    with pytest.raises(ValueError, match="hand mesh is not watertight"):
        intersection_volume_voxels(open_mesh, good)
    with pytest.raises(ValueError, match="hand mesh is not watertight"):
        contact_geometry(open_mesh, good)
    with pytest.raises(ValueError, match="obj is an empty mesh"):
        intersection_volume(good, trimesh.Trimesh())
    with pytest.raises(ValueError, match="method must be"):
        max_penetration(good, good, method="vertex")
    with pytest.raises(ValueError, match="pitch must be positive"):
        intersection_volume_voxels(good, good, pitch=0.0)
