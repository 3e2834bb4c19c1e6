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
    surf = max_penetration(probe, ball, method="vertices")
    near = max_penetration(probe, ball, method="cpf")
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
    # The palm's pole is 10 mm from the far side of a 30 mm thick object, so the object's
    # middle, 15 mm deep, is inside the palm (measured 14.99 mm; 9.99 mm on the hand's
    # surface); the overlap of two ellipsoids of ~250 cm3 (66.6 cm3 exact, 38.5 cm3 Hasson).
    assert 14.0 < d["max_penetration_mm"] <= 15.0
    surface = max_penetration(hand_mesh(scenes, 0, smooth=True, segments=48),
                              object_mesh(scenes, 0, segments=48), method="faces")
    assert 8.0 < surface * 1e3 < 12.0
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
    with pytest.raises(ValueError, match="tol must be positive"):
        max_penetration(good, good, tol=0.0)
    with pytest.raises(ValueError, match="hand mesh is not watertight"):
        max_penetration(open_mesh, good)  # the default measures faces: a closed hand
    inner = open_mesh.copy().apply_scale(0.5)  # vertices 15 mm deep: an open hand is fine
    assert max_penetration(inner, good, method="vertices") == pytest.approx(0.015, abs=1e-3)
    with pytest.raises(ValueError, match="pitch must be positive"):
        intersection_volume_voxels(good, good, pitch=0.0)


# -- max penetration over the hand's faces and solid ------------------------------------------

def corner_down(edge, depth, into):
    """A cube of side ``edge`` standing on a corner: its body diagonal along z, the corner
    ``depth`` below the plane z = ``into``. Near that corner the depth below the cube's surface
    of a point on the plane is its distance to the nearest of three faces, largest (depth /
    sqrt 3) on the diagonal."""
    cube = trimesh.creation.box(extents=(edge, edge, edge))
    cube.apply_transform(trimesh.geometry.align_vectors([1.0, 1.0, 1.0], [0.0, 0.0, 1.0]))
    cube.apply_translation((0.0, 0.0, into - depth - cube.vertices[:, 2].min()))
    return cube


def dense_depth(hand, obj, n):
    """The largest depth inside ``obj`` of a barycentric grid of n subdivisions on every hand
    face (trimesh's signed distance, positive inside), and h: the grid's covering radius, the
    farthest any point of the hand's surface is from a grid point. The depth is 1-Lipschitz,
    so the true maximum over the faces lies in [sampled, sampled + h]."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    lam = np.stack((i[keep], j[keep], n - i[keep] - j[keep]), 1) / n
    tris = hand.triangles
    pts = np.einsum("ck,tkd->tcd", lam, tris).reshape(-1, 3)
    sd = trimesh.proximity.signed_distance(obj, pts)
    edge = np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=2).max() / n
    return max(float(sd.max()), 0.0), edge / math.sqrt(3)  # sub-triangles' circumradius bound


def test_faces_find_an_object_corner_between_hand_vertices():
    """The issue's case: vertices read far less than the faces. A 6 cm cube's corner 12 mm
    into the top face of a hand box whose only vertices are its 8 corners."""
    hand = box((0.08, 0.08, 0.03), (0.0, 0.0, 0.0))
    obj = corner_down(0.06, 0.012, 0.015)
    exact = 0.012 / math.sqrt(3)  # 6.93 mm
    assert max_penetration(hand, obj, method="vertices") == 0.0
    for method in ("faces", "solid"):
        # the result is a depth some point has, at most tol below the maximum; float64
        # throughout except the boolean's float32 vertices (~1e-9 m here)
        got = max_penetration(hand, obj, method=method)
        assert exact - 1e-6 - 1e-8 <= got <= exact + 1e-8


@pytest.fixture(scope="module")
def coarse_hand():
    """A coarse palm-sized ellipsoid (an 80-face icosphere scaled to 90 x 80 x 30 mm) and a
    cube corner pushed 8 mm into it between vertices (face 0's centroid)."""
    hand = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    hand.apply_scale((0.045, 0.04, 0.015))
    f = hand.faces[0]
    centre, normal = hand.vertices[f].mean(0), hand.face_normals[0]
    obj = corner_down(0.05, 0.008, 0.0)
    obj.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, -1.0], -normal))
    obj.apply_translation(centre)
    return hand, obj


def test_faces_match_dense_sampling_of_a_coarse_hand(coarse_hand):
    hand, obj = coarse_hand
    got = max_penetration(hand, obj, method="faces")
    sampled, h = dense_depth(hand, obj, 40)
    # the grid's max is a true depth (<= got + tol); got is a true depth (<= sampled + h)
    assert sampled - 1e-6 <= got <= sampled + h + 1e-9
    assert got > 3e-3  # the corner's 8 mm push, tilted: ~4.6 mm
    assert max_penetration(hand, obj, method="vertices") < 0.5 * got
    assert max_penetration(hand, obj) == pytest.approx(got, abs=1e-12)  # the core is outside


def test_solid_counts_an_object_the_hand_encloses():
    """A ball wholly inside the hand: no hand surface point is inside it, so the surface
    measures read 0; the solid's deepest point is the ball's centre, its inner radius deep."""
    hand = sphere(0.03, subdivisions=3)
    ball = sphere(0.008, (0.004, 0.0, 0.0), subdivisions=2)
    inner = np.min(np.abs(np.einsum("ij,ij->i", ball.face_normals,
                                    ball.triangles[:, 0] - (0.004, 0.0, 0.0))))
    assert max_penetration(hand, ball, method="faces") == 0.0
    assert max_penetration(hand, ball, method="vertices") == 0.0
    # the inner-ball programme (HiGHS, solved in mm) to ~1e-9 m
    assert max_penetration(hand, ball) == pytest.approx(inner, abs=1e-8)


def dumbbell(centre, radius):
    """A non-convex object: two balls 3 radii apart joined by a rod a third as thick."""
    c = np.asarray(centre, dtype=np.float64)
    a, b = sphere(radius, c, subdivisions=2), sphere(radius, c + (3 * radius, 0, 0), 2)
    rod = trimesh.creation.cylinder(radius=radius / 3, height=3 * radius, sections=12)
    rod.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], [1, 0, 0]))
    rod.apply_translation(c + (1.5 * radius, 0, 0))
    out = trimesh.boolean.union([a, b, rod], engine="manifold")
    assert out.is_watertight and not out.is_convex
    return out


def test_solid_search_finds_the_core_of_a_non_convex_object():
    # One ball of the dumbbell inside the hand, the rod leaving it: the deepest hand-surface
    # point is on the rod (<= 2 mm), the deepest solid point the ball's centre (~6 mm).
    hand = sphere(0.012, subdivisions=3)
    obj = dumbbell((0.0, 0.0, 0.0), 0.006)
    faces = max_penetration(hand, obj, method="faces")
    assert 0.0 < faces <= 0.002 + 1e-6
    centre_depth = trimesh.proximity.closest_point(obj, np.zeros((1, 3)))[1][0]
    got = max_penetration(hand, obj)
    # a true depth, at most tol = 1e-6 below the maximum, which is at least the centre's
    assert centre_depth - 1e-6 <= got <= 0.006
    # the search's answer is also a true depth of a point inside both: no overestimate
    sampled = trimesh.proximity.signed_distance(obj, hand.sample(20000, seed=0) * 0.999)
    assert got >= sampled.max() - 1e-6


@pytest.fixture(scope="module")
def crease_scenes():
    """The template hand with its index finger flexed and a 6 mm ball at the joint between
    its proximal and middle segments (links 1 and 2), moved -4, 0 and +4 mm along x."""
    model = HandModel()
    beta, theta, phi = (x.double() for x in model.zeros(3))
    theta[:, 2, 2] = theta[:, 3, 2] = 0.9
    with torch.no_grad():
        st = model(beta, theta, phi)
    centres, radii = st.centres.clone(), st.radii.clone()
    joint = 0.5 * (centres[0, 2] + centres[0, 3])
    for k, dx in enumerate((-0.004, 0.0, 0.004)):
        centres[k, 0] = joint + torch.tensor([dx, 0.0, 0.0], dtype=torch.float64)
        radii[k, 0] = 0.006
    return type(st)(centres, radii, st.rotations, st.joints)


def test_smoothing_never_lowers_the_solid_penetration(crease_scenes):
    """The smoothed hand (segments and their convex hulls) contains the raw one, so its
    deepest point inside the object is at least as deep. The surface measures are not
    monotone: the hull can enclose the ball (faces read 0 where the raw hand reads ~4 mm)."""
    faces_drop = 0.0
    for k in range(3):
        raw = scene_contact_geometry(crease_scenes, k, smooth=False, segments=24)
        smooth = scene_contact_geometry(crease_scenes, k, smooth=True, segments=24)
        assert raw.max_penetration_mm > 1.0
        # tol = 1e-6 m on each side, in mm
        assert smooth.max_penetration_mm >= raw.max_penetration_mm - 2e-3
        hands = [hand_mesh(crease_scenes, k, smooth=s, segments=24) for s in (False, True)]
        obj = object_mesh(crease_scenes, k, segments=24)
        f_raw, f_smooth = (max_penetration(h, obj, method="faces") for h in hands)
        faces_drop = max(faces_drop, f_raw - f_smooth)
    assert faces_drop > 2e-3
