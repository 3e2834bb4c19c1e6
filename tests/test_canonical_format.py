"""The canonical sample format: schema checks, atomic sharded writes, reading and validation."""

import itertools
import json

import numpy as np
import pytest
import torch

from hoe_train.data.schema import (
    FIELDS,
    FLAGS,
    STRINGS,
    SampleError,
    check_columns,
    check_sample,
    check_samples,
    empty_sample,
)
from hoe_train.data.shards import (
    INDEX,
    CanonicalDataset,
    DatasetError,
    ShardWriter,
    validate_dataset,
)
from hoe_train.hand import HandModel


def _sample(k: int, *, hand=True, obj=True) -> dict:
    s = empty_sample()
    rng = np.random.default_rng(k)
    model = HandModel()
    beta = torch.zeros(1, 16, 3, dtype=torch.float64)
    theta = torch.zeros(1, 16, 3, dtype=torch.float64)
    theta[0, 0] = torch.tensor([np.pi, 0.0, 0.0])  # palm facing the camera
    state = model(beta, theta)
    palm = np.array([0.0, 0.0, 0.5])
    kmat = np.array([[600.0, 0, 128], [0, 600.0, 128], [0, 0, 1]])
    joints = state.joints[0].numpy() + palm
    uv = (joints / joints[:, 2:]) @ kmat.T
    s.update(image=rng.integers(0, 255, (256, 256, 3), dtype=np.uint8), K=kmat,
             sample_id=f"s{k:04d}", source="test", object_id="C0" if obj else "",
             object_mesh="cbf:C0" if obj else "")
    has = np.zeros(len(FLAGS), bool)
    if hand:
        s.update(joints_3d=joints, joints_2d=uv[:, :2], beta=beta[0].numpy(),
                 theta=theta[0].numpy(), palm_centre=palm)
        s["hand_mask"][100:150, 100:150] = True
        has[[FLAGS.index(f) for f in ("hand_3d", "hand_2d", "hand_mask", "hand_ellipsoids")]] = 1
    if obj:
        centre = state.centres[0, 0].numpy() + palm
        s.update(object_centre_3d=centre, object_centre_2d=(kmat @ centre)[:2] / centre[2],
                 object_rotation=state.rotations[0, 0].numpy(), phi=np.zeros(9),
                 object_mass=0.0871, object_friction=0.689)
        s["object_mask"][120:160, 90:140] = True
        has[[FLAGS.index(f) for f in ("object_pose", "object_mask", "object_physics")]] = 1
    s.update(centres=state.centres[0].numpy() + palm, radii=state.radii[0].numpy(),
             rotations=state.rotations[0].numpy(), has=has)
    return s


def test_round_trip_in_shards(tmp_path):
    samples = [_sample(k, hand=k != 3, obj=k != 1) for k in range(5)]
    with ShardWriter(tmp_path / "ds", shard_size=2, source="test") as w:
        for s in samples:
            w.add(s)
    index = json.loads((tmp_path / "ds" / INDEX).read_text())
    assert [s["count"] for s in index["shards"]] == [2, 2, 1]
    assert validate_dataset(tmp_path / "ds") == 5
    ds = CanonicalDataset(tmp_path / "ds")
    assert len(ds) == 5
    for k, s in enumerate(samples):
        got = ds[k]
        ref = check_sample(s)
        for name, value in ref.items():
            if isinstance(value, str):
                assert got[name] == value
            else:
                np.testing.assert_array_equal(got[name], value, err_msg=name)
    assert np.isnan(ds[3]["joints_3d"]).all() and not ds[3]["has"][0]  # object-only sample
    assert ds[-1]["sample_id"] == "s0004"
    with pytest.raises(IndexError):
        ds[5]


BAD = [
    (lambda s: s.update(joints_3d=s["joints_3d"] * 1000), "joints_3d must be in metres"),
    (lambda s: s.update(radii=s["radii"] * 1000), "radii must be in"),
    (lambda s: s["joints_2d"].__setitem__((0, 0), np.nan), "joints_2d has NaN"),
    (lambda s: s.update(K=np.eye(3) * -1), "K must be a pinhole"),
    (lambda s: s.update(image=s["image"][:128]), r"image must have shape \(256, 256, 3\)"),
    (lambda s: s.update(image=s["image"].astype(np.float32)), "image must be uint8"),
    (lambda s: s.update(object_mass=87.1), "object_mass must be in"),
    (lambda s: s.update(object_rotation=2 * np.eye(3)), "object_rotation must be a proper"),
    (lambda s: s.pop("sample_id"), "missing field"),
    (lambda s: s.update(phi=np.full(9, np.nan)), "phi has NaN"),
    (lambda s: s.update(sample_id=""), "sample_id must not be empty"),
    (lambda s: s["rotations"].__setitem__(5, np.diag([1.0, 1.0, -1.0])), "proper rotation"),
    (lambda s: s.update(object_friction=2.5), "object_friction in"),
    # float32(1e-5) is below the 1e-5 kg bound, though a float32 comparison calls them equal
    (lambda s: s.update(object_mass=np.float32(1e-5)), "object_mass must be in"),
    (lambda s: s["radii"].__setitem__((3, 0), 1.5), "radii must be in"),
    # orthonormal within 1e-4, determinants 1 + 1.05e-4 and 1 + 1.35e-4: the object's rule is
    # strict (< 1e-4), the ellipsoids' that of np.isclose (<= 1e-4 + 1e-5)
    (lambda s: s.update(object_rotation=s["object_rotation"] * (1 + 0.35e-4)),
     "object_rotation must be a proper"),
    (lambda s: s["rotations"].__setitem__(4, s["rotations"][4] * (1 + 0.45e-4)),
     "rotations of the present ellipsoids"),
    (lambda s: s["joints_2d"].__setitem__((3, 0), s["joints_2d"][3, 0] + 50),
     r"joints_2d must be the projection of joints_3d with K .*off by 50 px at joint 3"),
    (lambda s: s["object_centre_2d"].__setitem__(1, s["object_centre_2d"][1] - 0.01),
     r"object_centre_2d must be the projection of object_centre_3d with K .*off by 0.01 px"),
]


@pytest.mark.parametrize("change, message", BAD)
def test_check_sample_names_the_problem(change, message):
    s = _sample(0)
    change(s)
    with pytest.raises(SampleError, match=message):
        check_sample(s, where="sample 's0000'")


@pytest.mark.parametrize("change, message", BAD)
def test_batched_checks_name_the_bad_sample_as_check_sample_does(change, message):
    """check_samples (and check_columns under it) find the same problem in a batch and name the
    sample that has it, not the first one."""
    samples = [_sample(k) for k in range(3)]
    change(samples[1])
    with pytest.raises(SampleError, match=message) as e:
        check_samples(samples)
    assert "'s0001'" in str(e.value) or "sample_id" in message or "missing" in message


def _columns(samples: list[dict]) -> dict:
    cols = {f: np.stack([np.asarray(s[f]) for s in samples]) for f in FIELDS}
    cols.update({f: [s[f] for s in samples] for f in STRINGS})
    return cols


def test_check_columns_refuses_columns_of_unequal_length():
    cols = _columns([_sample(k) for k in range(3)])
    cols["radii"] = cols["radii"][:2]
    with pytest.raises(SampleError, match="radii has 2 rows, sample_id 3"):
        check_columns(cols)
    cols = _columns([_sample(k) for k in range(3)])
    cols["object_id"] = cols["object_id"][:1]
    with pytest.raises(SampleError, match="object_id has 1 rows"):
        check_columns(cols)
    cols = _columns([_sample(k) for k in range(3)])
    cols["object_mass"] = np.float32(0.1)  # one value for all: not a column
    with pytest.raises(SampleError, match="object_mass has None rows"):
        check_columns(cols)
    cols = _columns([_sample(k) for k in range(3)])
    cols["source"] = ["test", 7, "test"]
    with pytest.raises(SampleError, match="'s0001': source must be a string"):
        check_columns(cols)


def test_batched_rules_agree_with_check_sample_near_every_bound():
    """The batched rules are check_sample's rules: over values on both sides of each bound and
    tolerance (and NaN) in samples with random annotation flags, check_columns refuses exactly
    the samples that check_sample refuses, with the same message."""
    rng = np.random.default_rng(0)
    base = [_sample(0), _sample(1, hand=False), _sample(2, obj=False)]
    eps = [0.0, 0.5e-4, 0.7e-4, 0.9e-4, 1.05e-4, 1.2e-4, 1e-3]
    changes = [
        lambda s, e: s.update(object_mass=np.float32(1e-5) * (1 - e)),
        lambda s, e: s.update(object_mass=50.0 + e),
        lambda s, e: s.update(object_friction=2.0 + e),
        lambda s, e: s.update(object_friction=-e),
        lambda s, e: s["radii"].__setitem__((3, 1), 1e-4 - e * 1e-4),
        lambda s, e: s["radii"].__setitem__((0, 2), 1.0 + e),
        lambda s, e: s["rotations"].__setitem__(7, np.diag([1.0 + e, 1.0, 1.0])),
        lambda s, e: s.update(object_rotation=np.diag([1.0, 1.0, 1.0 + e])),
        # a uniform scale: orthonormal within tolerance while the determinant is not (3e/2)
        lambda s, e: s["rotations"].__setitem__(7, s["rotations"][7] * (1 + e / 2)),
        lambda s, e: s.update(object_rotation=s["object_rotation"] * (1 + e / 2)),
        lambda s, e: s["K"].__setitem__((2, 2), 1.0 + e * 100),
        lambda s, e: s["joints_3d"].__setitem__((4, 2), -e),
        lambda s, e: s["joints_3d"].__setitem__((4, 0), 10.0 + e * 1e4),
        lambda s, e: s["centres"].__setitem__((int(rng.integers(17)), 0), np.nan),
        lambda s, e: s["theta"].__setitem__((2, 1), np.nan),
        lambda s, e: s["phi"].__setitem__(3, np.inf),
        # the projection rule's tolerance is some 1e-4 px: e * 10 px crosses it
        lambda s, e: s["joints_2d"].__setitem__((5, 1), s["joints_2d"][5, 1] + e * 10),
        lambda s, e: s["object_centre_2d"].__setitem__(0, s["object_centre_2d"][0] - e * 10),
    ]
    refused = 0
    for change, e, b in itertools.product(changes, eps, base):
        s = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in b.items()}
        change(s, e)
        try:
            check_sample(s, where="x")
            expected = None
        except SampleError as err:
            expected = str(err)
        if expected is None:
            check_columns(_columns([s]), where=lambda i: "x")
            continue
        refused += 1
        with pytest.raises(SampleError) as got:
            check_columns(_columns([s]), where=lambda i: "x")
        assert str(got.value) == expected
    assert 40 < refused < len(changes) * len(eps) * 2  # both sides of the bounds were exercised


def test_batched_writes_equal_sample_by_sample_writes(tmp_path):
    """add_many and add_columns, with batches that straddle shard boundaries, write the same
    shards as add."""
    samples = [_sample(k, hand=k != 3, obj=k != 1) for k in range(7)]
    with ShardWriter(tmp_path / "one", shard_size=3) as w:
        for s in samples:
            w.add(s)
    with ShardWriter(tmp_path / "many", shard_size=3) as w:
        w.add_many(samples[:2])
        w.add_columns(_columns(samples[2:6]))
        w.add(samples[6])
    assert validate_dataset(tmp_path / "many") == 7
    a, b = CanonicalDataset(tmp_path / "one"), CanonicalDataset(tmp_path / "many")
    assert a.index["shards"] == b.index["shards"]
    for k in range(7):
        for name, value in a[k].items():
            np.testing.assert_array_equal(b[k][name], value, err_msg=name)
    with ShardWriter(tmp_path / "dup") as w:
        w.add_columns(_columns(samples[:2]))
        with pytest.raises(SampleError, match="'s0001'.*already written"):
            w.add_many(samples[1:3])


def test_object_only_sample_needs_no_phi():
    """phi is the object relative to the palm: an object-only sample (no hand) may leave it NaN."""
    s = _sample(0, hand=False)
    s["phi"] = np.full(9, np.nan)
    assert np.isnan(check_sample(s)["phi"]).all()


def test_interrupted_writes_leave_only_complete_shards(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="stop"):
        with ShardWriter(root, shard_size=2) as w:
            for k in range(3):
                w.add(_sample(k))
            raise RuntimeError("stop")
    assert validate_dataset(root) == 2  # the third sample's shard never appeared
    assert sorted(p.name for p in root.iterdir()) == [INDEX, "shard-00000"]
    # a crash in the middle of writing a shard's files
    calls = {"n": 0}
    real_header = np.lib.format.write_array_header_1_0

    def failing_header(f, d):  # the shard's fifth file
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError("disk full")
        real_header(f, d)

    monkeypatch.setattr(np.lib.format, "write_array_header_1_0", failing_header)
    with pytest.raises(OSError, match="disk full"):
        with ShardWriter(root, shard_size=2, resume=True) as w:
            w.add(_sample(10))
            w.add(_sample(11))
    monkeypatch.setattr(np.lib.format, "write_array_header_1_0", real_header)
    assert sorted(p.name for p in root.iterdir()) == [INDEX, "shard-00000"]
    assert validate_dataset(root) == 2
    with ShardWriter(root, shard_size=2, resume=True) as w:  # resuming continues the numbering
        w.add(_sample(10))
    assert validate_dataset(root) == 3
    with pytest.raises(DatasetError, match="already exists"):
        ShardWriter(root)


def test_validator_names_the_first_bad_sample(tmp_path):
    root = tmp_path / "ds"
    with ShardWriter(root, shard_size=4) as w:
        for k in range(4):
            w.add(_sample(k))
    radii = np.load(root / "shard-00000" / "radii.npy")
    radii[2] *= 1000  # sample 2 written in millimetres
    np.save(root / "shard-00000" / "radii.npy", radii)
    with pytest.raises(DatasetError, match=r"shard-00000\[2\] \(sample_id 's0002'\).*radii"):
        validate_dataset(root)
    np.save(root / "shard-00000" / "radii.npy", radii[:3])
    with pytest.raises(DatasetError, match=r"radii.npy: expected float32 \(4, 17, 3\)"):
        validate_dataset(root)
    (root / "shard-00000" / "radii.npy").write_bytes(b"not numpy")
    with pytest.raises(DatasetError, match="unreadable shard"):
        validate_dataset(root)
    with pytest.raises(DatasetError, match="no dataset index"):
        CanonicalDataset(tmp_path)


def test_duplicate_ids_are_refused(tmp_path):
    with ShardWriter(tmp_path / "ds") as w:
        w.add(_sample(0))
        with pytest.raises(SampleError, match="already written"):
            w.add(_sample(0))


def test_dataloader_workers_read_everything(tmp_path):
    with ShardWriter(tmp_path / "ds", shard_size=3) as w:
        for k in range(7):
            w.add(_sample(k))
    ds = CanonicalDataset(tmp_path / "ds")
    ids = [ds[0]["sample_id"]]  # opens shard 0 in the parent before forking
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2,
                                         collate_fn=lambda b: [s["sample_id"] for s in b])
    ids = [i for batch in loader for i in batch]
    assert ids == [f"s{k:04d}" for k in range(7)]


def test_projection_rule_allows_float32_rounding_only():
    """joints_2d and object_centre_2d are the projections of joints_3d and object_centre_3d with
    K, up to the float32 rounding of the stored values: the nearest float32 neighbours of the
    stored 2D points, 3D points and K pass; 0.01 px off is refused. Without ``hand_2d`` (or
    ``hand_3d``) no projection is checked."""
    base = check_sample(_sample(0))
    up = lambda a: np.nextafter(a, np.float32(np.inf), dtype=np.float32)  # noqa: E731
    for name in ("joints_2d", "object_centre_2d", "joints_3d", "object_centre_3d", "K"):
        s = dict(base, **{name: up(base[name])})
        check_sample(s)
    for name in ("joints_2d", "object_centre_2d"):
        s = dict(base, **{name: base[name] + np.float32(0.01)})
        with pytest.raises(SampleError, match=f"{name} must be the projection"):
            check_sample(s)
    for flag in ("hand_2d", "hand_3d"):
        s = dict(base, joints_2d=base["joints_2d"] + 50, has=base["has"].copy())
        s["has"][FLAGS.index(flag)] = False
        check_sample(s)

