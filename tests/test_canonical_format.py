"""The canonical sample format: schema checks, atomic sharded writes, reading and validation."""

import itertools
import json
import os
import shutil
import zlib

import numpy as np
import pytest
import torch

from hoe_train.data.schema import (
    FIELDS,
    FLAGS,
    SCHEMA_VERSION,
    STRINGS,
    SampleError,
    check_columns,
    check_sample,
    check_samples,
    empty_sample,
)
from hoe_train.data.shards import (
    CHECKSUMS,
    INDEX,
    CanonicalDataset,
    DatasetError,
    ShardWriter,
    validate_dataset,
    write_shard,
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
    # the simulation verdict (schema 4): present values >= 0 (+inf: the rollout failed)
    (lambda s: _simulated(s, disp=np.nan), "sim_displacement must be >= 0 .*got nan"),
    (lambda s: _simulated(s, cost=-0.5), "stability_cost must be >= 0 .*got -0.5"),
    (lambda s: _simulated(s, held=True, disp=np.inf), "sim_displacement is inf .* held"),
    (lambda s: _simulated(s, held=True).update(held=True, has=_without(s, "simulation")),
     "held is True although 'simulation' is absent"),
    (lambda s: _simulated(s).update(has=_without(s, "hand_ellipsoids")),
     "'simulation' needs 'hand_ellipsoids' and 'object_pose'"),
]


def _without(s: dict, flag: str) -> np.ndarray:
    has = s["has"].copy()
    has[FLAGS.index(flag)] = False
    return has


def _simulated(s: dict, *, held: bool = True, disp: float = 0.003, cost: float = 0.02) -> dict:
    """``s`` with a simulation verdict (Disp. [m], SC)."""
    s.update(held=held, sim_displacement=disp, stability_cost=cost)
    s["has"][FLAGS.index("simulation")] = True
    return s


def test_simulation_verdicts_are_stored_with_their_flag(tmp_path):
    """A held sample, a failed rollout (inf, not held) and samples without a verdict (NaN, no
    flag; a hand-only one too) are valid and read back as written."""
    samples = [_simulated(_sample(0)), _simulated(_sample(1), held=False, disp=np.inf,
                                                  cost=np.inf),
               _sample(2), _sample(3, obj=False)]
    for s in samples:
        check_sample(s)
    with ShardWriter(tmp_path / "ds") as w:
        w.add_many(samples)
    ds = CanonicalDataset(tmp_path / "ds")
    sim = FLAGS.index("simulation")
    assert [bool(ds[i]["has"][sim]) for i in range(4)] == [True, True, False, False]
    assert [bool(ds[i]["held"]) for i in range(4)] == [True, False, False, False]
    assert ds[0]["sim_displacement"] == np.float32(0.003) and np.isinf(ds[1]["stability_cost"])
    assert np.isnan(ds[2]["sim_displacement"]) and np.isnan(ds[3]["stability_cost"])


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
    _reseal(root / "shard-00000")  # by the writer, so that the checksums agree
    with pytest.raises(DatasetError, match=r"shard-00000\[2\] \(sample_id 's0002'\).*radii"):
        validate_dataset(root)
    np.save(root / "shard-00000" / "radii.npy", radii[:3])
    with pytest.raises(DatasetError, match=r"radii.npy: expected float32 \(4, 17, 3\)"):
        validate_dataset(root)
    (root / "shard-00000" / "radii.npy").write_bytes(b"not numpy")
    with pytest.raises(DatasetError, match="radii.npy: not a .npy file"):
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


def _dataset(root, n: int = 4, shard_size: int = 4):
    with ShardWriter(root, shard_size=shard_size) as w:
        for k in range(n):
            w.add(_sample(k))
    return root / "shard-00000"


def _reseal(folder) -> None:
    """Rewrite the shard's checksums.json for its files as they are now: a shard damaged by
    its writer rather than after writing, which only the file checks can catch."""
    manifest = json.loads((folder / CHECKSUMS).read_text())
    for name, entry in manifest["files"].items():
        data = (folder / name).read_bytes()
        entry.update(size=len(data), crc32=f"{zlib.crc32(data):08x}")
    (folder / CHECKSUMS).write_text(json.dumps(manifest))


def _flip(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def test_every_shard_file_is_listed_with_its_size_and_checksum(tmp_path):
    """checksums.json lists each file of the shard with its size and CRC-32, as computed here
    from the files; write_shard's staged shards carry it too."""
    folder = _dataset(tmp_path / "ds")
    manifest = json.loads((folder / CHECKSUMS).read_text())
    names = sorted([f"{f}.npy" for f in FIELDS] + ["strings.json"])
    assert manifest["algorithm"] == "crc32" and sorted(manifest["files"]) == names
    assert sorted(p.name for p in folder.iterdir()) == sorted([*names, CHECKSUMS])
    for name, entry in manifest["files"].items():
        data = (folder / name).read_bytes()
        assert entry == {"size": len(data), "crc32": f"{zlib.crc32(data):08x}"}, name
    tmp = write_shard(tmp_path / "ds", "shard-00001", [_sample(9)], staged=True)
    assert sorted(json.loads((tmp / CHECKSUMS).read_text())["files"]) == names


def _npy_with_header(path, header: bytes) -> None:
    path.write_bytes(np.lib.format.MAGIC_PREFIX + b"\x01\x00" + len(header).to_bytes(2, "little")
                     + header)


DAMAGE = [  # (what, damage to shard-00000 of 4 samples, the message: file and expectation)
    ("missing shard", lambda d: shutil.rmtree(d), r"shard-00000: listed in .*index.json but"),
    ("missing file", lambda d: (d / "radii.npy").unlink(), r"radii.npy: missing"),
    ("truncated", lambda d: os.truncate(d / "image.npy", (d / "image.npy").stat().st_size - 9),
     r"image.npy: 786\d+ bytes, its header \(uint8 \(4, 256, 256, 3\)\) needs 786\d+"),
    ("appended", lambda d: open(d / "K.npy", "ab").write(b"\0" * 4),
     r"K.npy: 2\d\d bytes, its header \(float32 \(4, 3, 3\)\) needs 2\d\d"),
    ("other shape", lambda d: np.save(d / "radii.npy", np.load(d / "radii.npy")[:3]),
     r"radii.npy: expected float32 \(4, 17, 3\) in C order, got float32 \(3, 17, 3\)"),
    ("other dtype", lambda d: np.save(d / "K.npy", np.load(d / "K.npy").astype(np.float64)),
     r"K.npy: expected float32 \(4, 3, 3\) in C order, got float64 \(4, 3, 3\)"),
    ("pickled objects", lambda d: np.save(d / "radii.npy", np.array([{}] * 4, dtype=object)),
     r"radii.npy: expected float32 \(4, 17, 3\) in C order, got object \(4,\)"),
    ("bad magic", lambda d: (d / "radii.npy").write_bytes(b"not numpy at all"),
     r"radii.npy: not a .npy file \(bad magic b'not nu'"),
    ("short file", lambda d: (d / "radii.npy").write_bytes(b"\x93NU"),
     r"radii.npy: not a .npy file \(bad magic b'\\x93NU'"),
    ("bad header", lambda d: _npy_with_header(d / "radii.npy", b"{'descr': <f4\n"),
     r"radii.npy: bad .npy header"),
    ("unknown .npy version", lambda d: (d / "radii.npy").write_bytes(
        np.lib.format.MAGIC_PREFIX + b"\x07\x00" + b"\0" * 80), r"radii.npy: bad .npy header"),
    ("size differs from the manifest", lambda d: (d / CHECKSUMS).write_text(
        (d / CHECKSUMS).read_text().replace('"size": ', '"size": 1', 1)),
     r"(image|hand_mask|object_mask|K).*.npy: \d+ bytes, checksums.json lists 1\d+"),
    ("no manifest", lambda d: (d / CHECKSUMS).unlink(), r"shard-00000.checksums.json: missing"),
    ("manifest not JSON", lambda d: (d / CHECKSUMS).write_text("{"),
     r"checksums.json: not valid JSON"),
    ("manifest without a file", lambda d: (d / CHECKSUMS).write_text(
        (d / CHECKSUMS).read_text().replace('"beta.npy"', '"x.npy"')),
     r"checksums.json: must list beta.npy with its size and crc32"),
    ("strings.json missing", lambda d: (d / "strings.json").unlink(), r"strings.json: missing"),
    ("strings.json not JSON", lambda d: ((d / "strings.json").write_text("{"), _reseal(d)),
     r"strings.json: not valid JSON"),
    ("strings.json short", lambda d: ((d / "strings.json").write_text(json.dumps(
        {s: ["a"] * (3 if s == "source" else 4) for s in STRINGS})), _reseal(d)),
     r"strings.json: 'source' must be a list of 4 strings"),
    ("strings.json not a dict", lambda d: ((d / "strings.json").write_text("[]"), _reseal(d)),
     r"strings.json: 'sample_id' must be a list of 4 strings"),
    ("a label's byte flipped", lambda d: _flip(d / "joints_3d.npy", 200),
     r"joints_3d.npy: checksum mismatch \(crc32 [0-9a-f]{8}, checksums.json lists [0-9a-f]{8}"),
    ("a string's byte flipped", lambda d: _flip(d / "strings.json", 20),
     r"strings.json: checksum mismatch"),
]


@pytest.mark.parametrize("damage, message", [d[1:] for d in DAMAGE], ids=[d[0] for d in DAMAGE])
def test_damaged_shards_are_reported_with_the_file(tmp_path, damage, message):
    """The reader (on first opening the shard) and the validator raise DatasetError naming the
    damaged file and what was expected, never numpy's or mmap's own errors."""
    folder = _dataset(tmp_path / "ds")
    damage(folder)
    for read in (lambda: CanonicalDataset(tmp_path / "ds")[1], lambda: validate_dataset(
            tmp_path / "ds")):
        with pytest.raises(DatasetError, match=message):
            read()


def test_validator_hashes_every_byte(tmp_path):
    """A byte flipped in the image or a mask (files the reader only checks by size and header
    on opening) is found by validate_dataset's full checksums."""
    for name in ("image.npy", "hand_mask.npy", "object_mask.npy"):
        folder = _dataset(tmp_path / name)
        _flip(folder / name, (folder / name).stat().st_size - 5)
        with pytest.raises(DatasetError, match=f"{name}: checksum mismatch"):
            validate_dataset(tmp_path / name)


def test_index_entries_and_versions_are_checked(tmp_path):
    _dataset(tmp_path / "ds")
    path = tmp_path / "ds" / INDEX
    index = json.loads(path.read_text())
    for bad in ({"name": "shard-00000"}, {"name": "../ds", "count": 4}, {"name": "x", "count": 0},
                {"name": "shard-00000", "count": "4"}, "shard-00000"):
        path.write_text(json.dumps(dict(index, shards=[bad])))
        with pytest.raises(DatasetError, match=r"index.json: shards\[0\] must be"):
            CanonicalDataset(tmp_path / "ds")
    path.write_bytes(b"\xff\xfe{}")
    with pytest.raises(DatasetError, match=r"index.json: not valid JSON"):
        CanonicalDataset(tmp_path / "ds")
    path.write_text("[]")
    with pytest.raises(DatasetError, match=r"index.json: expected a JSON object, got list"):
        CanonicalDataset(tmp_path / "ds")
    path.write_text(json.dumps(dict(index, schema_version=SCHEMA_VERSION - 1)))
    with pytest.raises(DatasetError, match=rf"schema_version {SCHEMA_VERSION - 1}, an older "
                       r"format .*held, sim_displacement, stability_cost.*regenerate it"
                       r".*hoe-convert.*hoe-synth"):
        CanonicalDataset(tmp_path / "ds")
    # a dataset of version 2 is told every change since, in order
    path.write_text(json.dumps(dict(index, schema_version=2)))
    with pytest.raises(DatasetError, match=r"schema_version 2, an older format .*added: "
                       r"per-file sizes and checksums.*; the simulation verdict: held"):
        validate_dataset(tmp_path / "ds")
    path.write_text(json.dumps(dict(index, schema_version=SCHEMA_VERSION + 1)))
    with pytest.raises(DatasetError, match=rf"schema_version {SCHEMA_VERSION + 1}.*newer"):
        validate_dataset(tmp_path / "ds")
