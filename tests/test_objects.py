"""The object catalogue: the CBF table in SI units, procedural meshes, mass and inertia."""

import math

import numpy as np
import pytest

from hoe_train.data.objects import (
    CBF_SHAPES,
    HAND_HELD_FRICTION,
    HAND_HELD_MASS,
    PROCEDURAL_SHAPES,
    ObjectSpec,
    catalogue,
    cbf_objects,
    density_mass,
    hand_held,
    inertia,
    object_mesh,
    random_objects,
)

HEADER = "id,category,shape,size_x_mm,size_y_mm,size_z_mm,mass_g,friction\n"
GOOD = "C0,C,cube,50,50,50,87.1,0.689\n"


def _spec(shape, size, mass=0.1):
    return ObjectSpec("t", "procedural", shape, size, mass, 0.5, "procedural")


def test_cbf_table_loads_in_si_units():
    cbf = cbf_objects()
    assert len(cbf) == 22
    assert [s.id for s in cbf[:3]] == ["A0", "A1", "A2"] and cbf[-1].id == "F6"
    assert {s.shape for s in cbf} == set(CBF_SHAPES)
    assert all(s.source == "cbf" for s in cbf)
    by_id = {s.id: s for s in cbf}
    c0 = by_id["C0"]
    assert c0.shape == "cube" and c0.category == "C"
    assert c0.size == pytest.approx((0.05, 0.05, 0.05))
    assert c0.mass == pytest.approx(0.0871)
    assert c0.friction == pytest.approx(0.689)
    assert by_id["F2"].size == pytest.approx((0.030, 0.058, 0.245))
    assert by_id["A2"].mass == pytest.approx(0.636e-3)
    assert by_id["D3"].size == pytest.approx((0.048, 0.048, 0.024))
    assert cbf_objects() is cbf  # the packaged table is parsed once


def test_catalogue_order_and_ids():
    cat = catalogue(8, seed=0)
    assert cat[:22] == cbf_objects()
    assert len(cat) == 30
    assert len({s.id for s in cat}) == 30
    assert catalogue() == cbf_objects()


@pytest.mark.parametrize("spec", catalogue(8, seed=0), ids=lambda s: s.id)
def test_catalogue_mesh_is_watertight_with_the_table_extents(spec):
    mesh = object_mesh(spec)
    assert mesh.vertices.dtype == np.float64
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    np.testing.assert_allclose(mesh.extents, spec.size, rtol=0.01)
    # Centred at the bounding-box centre of the object frame.
    np.testing.assert_allclose(mesh.bounds.mean(0), 0.0, atol=1e-9)
    # The volume cannot exceed the bounding box.
    assert mesh.volume <= np.prod(spec.size) * (1 + 1e-9)


def test_all_procedural_shapes_appear():
    assert {s.shape for s in random_objects(40, seed=3)} == set(PROCEDURAL_SHAPES)


@pytest.mark.parametrize("shape", ["sphere", "ellipsoid"])
def test_ellipsoid_volume(shape):
    size = np.array([0.048, 0.048, 0.024])  # D3, oblate
    mesh = object_mesh(_spec(shape, size))
    a, b, c = size / 2
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * a * b * c, rel=0.01)


def test_analytic_volumes_of_the_other_shapes():
    sx, sy, sz = 0.030, 0.058, 0.245
    cyl = math.pi * sx * sy / 4
    want = {
        "column": cyl * sz,
        "cone": cyl * sz / 3,
        "prism": sx * sy / 2 * sz,
        "box": sx * sy * sz,
    }
    for shape, v in want.items():
        assert object_mesh(_spec(shape, (sx, sy, sz))).volume == pytest.approx(v, rel=0.01), shape
    # Capsule, circular: cylinder of length h - 2r plus one whole sphere.
    r, h = 0.01, 0.08
    v = math.pi * r**2 * (h - 2 * r) + 4 / 3 * math.pi * r**3
    assert object_mesh(_spec("capsule", (2 * r, 2 * r, h))).volume == pytest.approx(v, rel=0.01)


def test_cone_and_prism_centres_of_mass():
    size = np.array([0.05, 0.04, 0.08])
    cone = object_mesh(_spec("cone", size))
    np.testing.assert_allclose(cone.center_mass, [0, 0, -size[2] / 4], atol=1e-4)
    prism = object_mesh(_spec("prism", size))
    np.testing.assert_allclose(prism.center_mass, [0, -size[1] / 6, 0], atol=1e-6)


def test_cube_inertia():
    a, b, c = 0.05, 0.03, 0.02
    mass = 0.0871
    got = inertia(object_mesh(_spec("box", (a, b, c))), mass)
    want = mass / 12 * np.diag([b**2 + c**2, a**2 + c**2, a**2 + b**2])
    np.testing.assert_allclose(got, want, rtol=0.01, atol=1e-12)
    cube = inertia(object_mesh(cbf_objects()[6]), mass)  # C0, a 5 cm cube
    np.testing.assert_allclose(cube, np.eye(3) * mass * 2 * 0.05**2 / 12, rtol=0.01)


def test_inertia_is_about_the_centre_of_mass():
    # Cone along z: I_zz = 3/10 m r^2 about the axis, I_xx = 3/80 m (4 r^2 + h^2) about the COM.
    r, h, m = 0.025, 0.077, 0.0467
    got = inertia(object_mesh(_spec("cone", (2 * r, 2 * r, h)), segments=128), m)
    np.testing.assert_allclose(
        np.diag(got), [3 / 80 * m * (4 * r**2 + h**2)] * 2 + [3 / 10 * m * r**2], rtol=0.01
    )
    assert np.abs(got - np.diag(np.diag(got))).max() < 1e-6 * got.max()


def test_density_mass_of_a_5cm_cube():
    mesh = object_mesh(_spec("cube", (0.05, 0.05, 0.05)))
    assert density_mass(mesh) == pytest.approx(0.0625)
    assert density_mass(mesh, 1000.0) == pytest.approx(0.125)


def test_random_objects_deterministic_and_in_range():
    a = random_objects(8, seed=7)
    assert a == random_objects(8, seed=7)
    assert a != random_objects(8, seed=8)
    assert random_objects(16, seed=7)[:8] == a  # object i depends on (seed, i) only
    sizes = np.array([s.size for s in cbf_objects()])
    lo, hi = sizes.min(0), sizes.max(0)
    for i, s in enumerate(random_objects(64, seed=1)):
        assert s.id == f"proc_{s.shape}_{i:04d}" and s.source == "procedural"
        assert s.shape in PROCEDURAL_SHAPES
        assert np.all(np.asarray(s.size) >= lo) and np.all(np.asarray(s.size) <= hi), s
        assert HAND_HELD_FRICTION[0] <= s.friction <= HAND_HELD_FRICTION[1]
        assert HAND_HELD_MASS[0] <= s.mass <= HAND_HELD_MASS[1]
        if s.shape == "capsule":
            assert s.size[2] >= min(s.size[:2])


def test_random_objects_mass_is_500_kg_per_m3_within_the_hand_held_range():
    clipped = 0
    for s in random_objects(40, seed=2):
        want = 500.0 * object_mesh(s).volume
        assert s.mass == pytest.approx(np.clip(want, *HAND_HELD_MASS), rel=1e-9)
        clipped += not HAND_HELD_MASS[0] <= want <= HAND_HELD_MASS[1]
    assert 0 < clipped < 40  # both cases occur


def test_hand_held_ranges_come_from_the_cbf_table():
    """The mass range is the table's; the friction range that of its 20 objects above 0.1
    (A0's 0.010 and D0's 0.086 are raised into it), and every synthetic catalogue object
    lies within both (the procedural capsules of 0.93 and 1.46 kg did not)."""
    cbf = cbf_objects()
    masses, frictions = [s.mass for s in cbf], [s.friction for s in cbf]
    assert HAND_HELD_MASS == pytest.approx((min(masses), max(masses)), rel=1e-12)  # g -> kg
    assert HAND_HELD_FRICTION == (min(f for f in frictions if f > 0.1), max(frictions))
    a0 = hand_held(cbf[0])
    assert a0.id == "A0" and a0.friction == HAND_HELD_FRICTION[0] and a0.mass == cbf[0].mass
    assert hand_held(cbf[6]) is cbf[6]  # C0 is in range: unchanged
    for s in [hand_held(s) for s in catalogue(200, seed=0)]:
        assert HAND_HELD_MASS[0] <= s.mass <= HAND_HELD_MASS[1], s
        assert HAND_HELD_FRICTION[0] <= s.friction <= HAND_HELD_FRICTION[1], s


@pytest.mark.parametrize("seed", [0, 1, 5])
def test_every_procedural_object_is_a_closed_solid(seed):
    """random_objects(n > 62, seed=0) raised "not a closed solid" at object 62, a thin capsule
    (12 x 80 x 289 mm), whose hull of two sphere meshes had a degenerate face."""
    for s in random_objects(120, seed=seed):
        mesh = object_mesh(s)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, s
        np.testing.assert_allclose(mesh.extents, s.size, rtol=1e-6)


@pytest.mark.parametrize("size", [(0.011636889716861772, 0.08049828707114548, 0.2886021721972783),
                                  (0.01, 0.152, 0.3), (0.01, 0.01, 0.3),
                                  (0.152, 0.152, 0.152), (0.02, 0.03, 0.0201)])
def test_extreme_capsules_are_closed_solids(size):
    mesh = object_mesh(_spec("capsule", size))
    assert mesh.is_watertight and mesh.is_winding_consistent
    np.testing.assert_allclose(mesh.extents, size, rtol=1e-6)
    r = min(size[:2]) / 2  # a cylinder of length h - 2r, and its caps make one ellipsoid
    sx, sy, sz = size
    want = math.pi * sx * sy / 4 * (sz - 2 * r) + math.pi / 3 * sx * sy * r
    assert mesh.volume == pytest.approx(want, rel=0.01)  # 64 segments: -0.6 % at most


def test_random_objects_custom_range():
    rng = [[0.02, 0.03, 0.04], [0.025, 0.035, 0.05]]
    for s in random_objects(16, seed=0, size_range=rng):
        assert np.all(np.asarray(s.size) >= rng[0]) and np.all(np.asarray(s.size) <= rng[1])
    with pytest.raises(ValueError, match="size_range"):
        random_objects(2, seed=0, size_range=[[0.05, 0.01, 0.01], [0.01, 0.02, 0.02]])
    with pytest.raises(ValueError, match="capsule"):
        random_objects(2, seed=0, size_range=[[0.05, 0.05, 0.01], [0.06, 0.06, 0.02]])


def _write(tmp_path, body):
    path = tmp_path / "objects.csv"
    path.write_text(HEADER + GOOD + body)
    return path


@pytest.mark.parametrize(
    ("row", "column"),
    [
        ("X1,X,pyramid,10,10,10,1,0.5\n", "shape"),
        ("X1,X,cube,10,-2,10,1,0.5\n", "size_y_mm"),
        ("X1,X,cube,10,10,0,1,0.5\n", "size_z_mm"),
        ("X1,X,cube,10,10,10,0,0.5\n", "mass_g"),
        ("X1,X,cube,10,10,10,abc,0.5\n", "mass_g"),
        ("X1,X,cube,10,10,10,1,2.5\n", "friction"),
        ("X1,X,cube,10,10,10,1,-0.1\n", "friction"),
        ("X1,X,cube,10,10,10,1,nan\n", "friction"),
        ("X1,X,cube,10,10,10,1\n", "friction"),
        ("C0,C,cube,10,10,10,1,0.5\n", "id"),
    ],
)
def test_malformed_csv_names_row_and_column(tmp_path, row, column):
    rid = row.split(",")[0]
    with pytest.raises(ValueError, match=rf"row '{rid}'.*column '{column}'"):
        cbf_objects(_write(tmp_path, row))


def test_custom_csv_and_bad_header(tmp_path):
    specs = cbf_objects(_write(tmp_path, "X1,X,ellipsoid,10,20,30,4,0.5\n"))
    assert [s.id for s in specs] == ["C0", "X1"]
    assert specs[1].size == pytest.approx((0.01, 0.02, 0.03)) and specs[1].mass == 0.004
    path = tmp_path / "bad.csv"
    path.write_text("id,shape\nC0,cube\n")
    with pytest.raises(ValueError, match="columns"):
        cbf_objects(path)


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError, match="shape"):
        _spec("torus", (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="size"):
        _spec("box", (0.1, 0.0, 0.1))
    with pytest.raises(ValueError, match="friction"):
        ObjectSpec("t", "x", "box", (0.1, 0.1, 0.1), 0.1, 3.0, "procedural")
    with pytest.raises(ValueError, match="capsule"):
        object_mesh(_spec("capsule", (0.04, 0.05, 0.03)))
    with pytest.raises(ValueError, match="segments"):
        object_mesh(_spec("box", (0.1, 0.1, 0.1)), segments=2)
    mesh = object_mesh(_spec("box", (0.1, 0.1, 0.1)))
    with pytest.raises(ValueError, match="density"):
        density_mass(mesh, -1.0)
    with pytest.raises(ValueError, match="mass"):
        inertia(mesh, 0.0)
    with pytest.raises(ValueError, match="watertight"):
        density_mass(mesh.submesh([np.arange(6)], append=True))
    with pytest.raises(ValueError, match="seed"):
        random_objects(2, seed=-1)
    with pytest.raises(ValueError, match="n must"):
        random_objects(-1, seed=0)


def test_spec_by_id_resolves_catalogue_references():
    from hoe_train.data.objects import spec_by_id

    cat = catalogue(12, seed=0)
    for spec in (cat[3], cat[22], cat[-1]):
        assert spec_by_id(spec.id) == spec
    with pytest.raises(ValueError, match="unknown catalogue object 'Q7'"):
        spec_by_id("Q7")
    wrong = cat[22].id.replace(cat[22].shape, next(s for s in ("box", "capsule")
                                                   if s != cat[22].shape))
    with pytest.raises(ValueError, match="is 'proc_"):
        spec_by_id(wrong)
