"""The built-in synthetic dataset: rendered samples agree with their own annotations."""

import numpy as np
import pytest
import torch

from hoe_train.data.schema import FLAGS, check_sample
from hoe_train.data.shards import CanonicalDataset, validate_dataset
from hoe_train.data.synth_cli import main, write_synthetic
from hoe_train.data.synthetic import SynthConfig, generate_batch, generate_columns
from hoe_train.geometry.silhouette import ellipse_mask, pinhole_ellipse
from hoe_train.hand import HandModel

HAND, OBJ = FLAGS.index("hand_3d"), FLAGS.index("object_pose")


@pytest.fixture(scope="module")
def batch():
    return generate_batch(7, 0, 12, SynthConfig(hand_only=0.3, object_only=0.2))


def test_samples_follow_the_schema_and_are_deterministic(batch):
    for s in batch:
        check_sample(s)
    again = generate_batch(7, 0, 12, SynthConfig(hand_only=0.3, object_only=0.2))
    for a, b in zip(batch, again, strict=True):
        np.testing.assert_array_equal(a["image"], b["image"])
        np.testing.assert_array_equal(a["joints_3d"], b["joints_3d"])
    other = generate_batch(8, 0, 12, SynthConfig(hand_only=0.3, object_only=0.2))
    assert not np.array_equal(other[0]["image"], batch[0]["image"])
    kinds = {(bool(s["has"][HAND]), bool(s["has"][OBJ])) for s in batch}
    assert (True, True) in kinds and len(kinds) >= 2


def _analytic_hand_mask(s):
    m, S, valid = pinhole_ellipse(*(torch.tensor(s[k][1:], dtype=torch.float64)
                                    for k in ("centres", "radii", "rotations")),
                                  torch.tensor(s["K"], dtype=torch.float64))
    assert valid.all()
    return ellipse_mask(m, S, 256, 256).any(0).numpy()


def test_masks_agree_with_analytic_silhouettes(batch):
    checked = seen = 0
    for s in batch:
        if not s["has"][HAND]:
            assert not s["hand_mask"].any()
            continue
        analytic = _analytic_hand_mask(s)
        visible = s["hand_mask"]
        assert visible.sum() > 500
        assert (visible & ~analytic).sum() <= 0.005 * visible.sum()  # visible within amodal
        if not s["has"][OBJ]:  # nothing in front of the hand: visible == amodal
            iou = (visible & analytic).sum() / (visible | analytic).sum()
            assert iou > 0.99, iou
            checked += 1
        if s["has"][OBJ]:  # visible masks are disjoint; a flat disk held against the palm
            # and seen from the back of the hand may be wholly hidden (seed 7, sample 5: E1)
            assert not (s["object_mask"] & visible).any()
            seen += bool(s["object_mask"].any())
    assert checked >= 1 and seen >= 1


def test_joints_project_into_the_hand_mask(batch):
    for s in batch:
        if not s["has"][HAND] or s["has"][OBJ]:
            continue
        mask = s["hand_mask"]
        grown = mask.copy()  # joints on the silhouette's edge count: grow the mask by 1 px
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        uv = np.rint(s["joints_2d"]).astype(int)
        inside = (uv >= 0).all(1) & (uv < 256).all(1)
        assert inside.all()
        assert grown[uv[:, 1], uv[:, 0]].all()


def test_ground_truth_reproduces_the_ellipsoids(batch):
    model = HandModel()
    for s in batch:
        if not (s["has"][HAND] and s["has"][OBJ]):
            continue
        state = model(*(torch.tensor(s[k], dtype=torch.float64)[None]
                        for k in ("beta", "theta", "phi")),
                      translation=torch.tensor(s["palm_centre"], dtype=torch.float64)[None])
        np.testing.assert_allclose(state.centres[0].numpy(), s["centres"], atol=1e-6)
        np.testing.assert_allclose(state.radii[0].numpy(), s["radii"], rtol=1e-5)
        np.testing.assert_allclose(state.joints[0].numpy(), s["joints_3d"], atol=1e-6)
        np.testing.assert_allclose(s["object_centre_3d"], s["centres"][0], atol=1e-6)


@pytest.mark.slow
def test_writer_is_deterministic_across_workers_and_cli(tmp_path, capsys):
    one = write_synthetic(tmp_path / "one", 8, seed=3, workers=1, batch_size=4,
                          contact_sheet_path=tmp_path / "sheet.png", progress=False)
    two = write_synthetic(tmp_path / "two", 8, seed=3, workers=2, batch_size=4, progress=False)
    assert one["samples"] == two["samples"] == 8 and validate_dataset(tmp_path / "two") == 8
    a, b = CanonicalDataset(tmp_path / "one"), CanonicalDataset(tmp_path / "two")
    for k in range(8):
        np.testing.assert_array_equal(a[k]["image"], b[k]["image"])
    assert (tmp_path / "sheet.png").stat().st_size > 10_000
    assert main(["--out", str(tmp_path / "cli"), "--n", "4", "--batch-size", "2"]) == 0
    assert "wrote 4 samples" in capsys.readouterr().out
    assert main(["--out", str(tmp_path / "cli"), "--n", "4"]) == 2  # exists: refused
    assert "already exists" in capsys.readouterr().err


def test_default_data_is_generated_once_and_reused(tmp_path, monkeypatch):
    import hoe_train.data.synth_cli as cli
    from hoe_train.data.default import ensure_synthetic

    root = ensure_synthetic(tmp_path, n=4, seed=1, progress=False)
    assert validate_dataset(root) == 4
    real = cli.write_synthetic

    def refuse(*a, **k):
        raise AssertionError("regenerated a valid dataset")

    monkeypatch.setattr(cli, "write_synthetic", refuse)
    assert ensure_synthetic(tmp_path, n=4, seed=1, progress=False) == root
    # a flipped byte (same size, valid header) is found by the checksums: regenerated
    image = root / "shard-00000" / "image.npy"
    good = image.read_bytes()
    image.write_bytes(good[:-7] + bytes([good[-7] ^ 1]) + good[-6:])
    calls = []
    monkeypatch.setattr(cli, "write_synthetic", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert ensure_synthetic(tmp_path, n=4, seed=1, progress=False) == root
    assert calls == [1] and image.read_bytes() == good
    (root / "shard-00000" / "radii.npy").write_bytes(b"broken")

    def interrupted(out, *a, **k):
        real(out, 2, seed=1, progress=False)  # part of the work, then the job dies
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "write_synthetic", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ensure_synthetic(tmp_path, n=4, seed=1, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # damaged one removed, no partial
    monkeypatch.setattr(cli, "write_synthetic", real)
    assert validate_dataset(ensure_synthetic(tmp_path, n=4, seed=1, progress=False)) == 4


@pytest.mark.cuda
def test_cuda_generation_matches_cpu():
    cpu = generate_batch(3, 0, 4)
    gpu = generate_batch(3, 0, 4, device="cuda")
    for a, b in zip(cpu, gpu, strict=True):
        assert a["sample_id"] == b["sample_id"]
        np.testing.assert_allclose(b["joints_3d"], a["joints_3d"], atol=1e-5, equal_nan=True)
        np.testing.assert_allclose(b["K"], a["K"], rtol=1e-5)
        for m in ("hand_mask", "object_mask"):
            assert (a[m] == b[m]).mean() > 0.995, m


@pytest.mark.cuda
def test_cuda_copies_to_host_equal_blocking_copies(monkeypatch):
    """The batch's results come off the GPU as non-blocking copies into page-locked memory
    with one synchronisation: the same bytes as a blocking ``.cpu()`` per tensor (a missing
    synchronisation would read buffers still being written)."""
    import hoe_train.data.synthetic as synthetic

    a = synthetic.generate_columns(3, 0, 64, device="cuda")
    monkeypatch.setattr(synthetic, "_to_host", lambda *ts: [t.cpu().numpy() for t in ts])
    b = synthetic.generate_columns(3, 0, 64, device="cuda")
    assert a.keys() == b.keys()
    for name, value in a.items():
        if isinstance(value, list):
            assert value == b[name], name
        else:
            np.testing.assert_array_equal(value, b[name], err_msg=name)


def test_default_data_are_keyed_by_generation_batch(tmp_path):
    from hoe_train.data.default import ensure_synthetic

    a = ensure_synthetic(tmp_path, n=3, seed=2, progress=False)
    b = ensure_synthetic(tmp_path, n=3, seed=2, progress=False, batch_size=2)
    assert a != b and validate_dataset(b) == 3
    with pytest.raises(ValueError, match="batch_size"):
        ensure_synthetic(tmp_path, n=3, seed=2, progress=False, batch_size=0)


def test_a_write_error_stops_the_job_and_leaves_only_complete_shards(tmp_path, monkeypatch):
    """The shards are written by a thread beside generation: an error there reaches the caller
    (the generation stops soon after) and the shard in progress is not written."""
    import hoe_train.data.synthetic as synthetic
    from hoe_train.data.schema import SampleError
    from hoe_train.data.shards import ShardWriter

    made = []
    real_batch, real_add = synthetic.generate_columns, ShardWriter.add_columns
    monkeypatch.setattr(synthetic, "generate_columns",
                        lambda *a, **k: made.append(a[1]) or real_batch(*a, **k))

    def add(self, columns):
        first = columns["sample_id"][0]
        if first.endswith("000003-0000"):  # batch 3: after shard 0 (batches 0, 1)
            raise SampleError(f"sample {first!r}: broken on purpose")
        real_add(self, columns)

    monkeypatch.setattr(ShardWriter, "add_columns", add)
    with pytest.raises(SampleError, match="broken on purpose"):
        write_synthetic(tmp_path / "ds", 40, seed=2, batch_size=2, shard_size=4,
                        progress=False)
    assert validate_dataset(tmp_path / "ds") == 4  # shard 0 only; shard 1 was in progress
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == ["index.json", "shard-00000"]
    assert len(made) < 20  # stopped early, not after generating everything


def test_an_interrupted_generation_leaves_only_complete_shards(tmp_path, monkeypatch):
    import hoe_train.data.synthetic as synthetic

    real_batch = synthetic.generate_columns

    def dying(seed, index, *a, **k):
        if index == 3:
            raise KeyboardInterrupt
        return real_batch(seed, index, *a, **k)

    monkeypatch.setattr(synthetic, "generate_columns", dying)
    with pytest.raises(KeyboardInterrupt):
        write_synthetic(tmp_path / "ds", 40, seed=2, batch_size=2, shard_size=4,
                        progress=False)
    # batches 0-1 make shard 0, unless the interrupt came before the writer thread reached
    # them (queued batches are dropped); batch 2 never makes a shard
    n = validate_dataset(tmp_path / "ds")
    names = sorted(p.name for p in (tmp_path / "ds").iterdir())
    assert (n, names) in ((4, ["index.json", "shard-00000"]), (0, ["index.json"]))


SIM = FLAGS.index("simulation")


@pytest.fixture(scope="module")
def simulated():
    """A batch with every kind: the default (held grasps kept) and with keep_unstable."""
    cfg = SynthConfig(hand_only=0.2, object_only=0.2)
    return (generate_batch(12, 0, 10, cfg),
            generate_batch(12, 0, 10, SynthConfig(hand_only=0.2, object_only=0.2,
                                                  keep_unstable=True)))


def test_every_hand_object_sample_carries_a_verdict_and_holds(simulated):
    """Issue 20: the synthetic ground truth often did not hold (MuJoCo 6 of 14). Each
    hand-and-object sample is simulated at generation; by default only held grasps are kept.
    Samples without a hand or without an object have no verdict (flag absent, NaN)."""
    from hoe_train.data.objects import HAND_HELD_FRICTION, HAND_HELD_MASS

    kept, _ = simulated
    both = [s for s in kept if s["has"][HAND] and s["has"][OBJ]]
    assert len(both) >= 3 and all(s["has"][SIM] for s in both)
    assert all(s["held"] and 0 <= s["sim_displacement"] < 0.02 for s in both)
    assert all(np.isfinite(s["stability_cost"]) for s in both)
    for s in kept:
        check_sample(s)
        if not (s["has"][HAND] and s["has"][OBJ]):
            assert not s["has"][SIM] and not s["held"]
            assert np.isnan(s["sim_displacement"]) and np.isnan(s["stability_cost"])
        if s["has"][OBJ]:  # hand-held physics (CBF's A0 at 0.010 is raised); rounding to
            # float32 is monotonic, so the stored values lie within the rounded bounds
            lo, hi = np.float32(HAND_HELD_MASS)
            assert lo <= s["object_mass"] <= hi
            lo, hi = np.float32(HAND_HELD_FRICTION)
            assert lo <= s["object_friction"] <= hi


def test_stored_verdicts_are_what_evaluation_simulates(simulated):
    """Re-simulating the stored samples (the scenes evaluation builds from them, MuJoCo C:
    deterministic) gives the stored verdicts, to float32 storage."""
    from hoe_train.data.verdict import (
        displacement,
        ground_truth_scenes,
        held_and_cost,
        verdict_backend,
    )

    for batch in simulated:
        rows = [s for s in batch if s["has"][SIM]]
        scenes, skipped = ground_truth_scenes(rows)
        assert not skipped
        backend = verdict_backend("mujoco", threads=1)
        held, cost = held_and_cost(scenes, backend)
        disp = displacement(scenes, backend)
        assert [bool(s["held"]) for s in rows] == held.tolist()
        np.testing.assert_array_equal([s["stability_cost"] for s in rows], cost.astype(np.float32))
        np.testing.assert_array_equal([s["sim_displacement"] for s in rows],
                                      disp.astype(np.float32))


def test_verdicts_do_not_depend_on_the_backends_history():
    """Issue 20: the verdicts' backend is kept for the process (its compiled models, on a GPU
    its Models and graphs, serve every later batch: shared_backend). A batch is the same,
    bit for bit on MuJoCo C, from a fresh backend and after other batches went through it."""
    from hoe_train.data.verdict import shared_backend

    cfg = SynthConfig(hand_only=0.0, object_only=0.0)
    shared_backend.cache_clear()
    fresh = generate_columns(3, 1, 6, cfg, threads=1)
    generate_columns(3, 0, 6, cfg, threads=1)
    again = generate_columns(3, 1, 6, cfg, threads=1)
    assert fresh["has"][:, SIM].all()
    for name, v in fresh.items():
        if isinstance(v, list):
            assert v == again[name], name
        else:
            np.testing.assert_array_equal(v, again[name], err_msg=name)


def test_keep_unstable_keeps_the_first_grasps_flagged(simulated):
    """With keep_unstable nothing is redrawn: the first grasps, some dropping the object
    (about 70 % of first grasps do), stored with their verdict; where the first grasp held,
    both runs store the same sample."""
    kept, unstable = simulated
    rows = [i for i, s in enumerate(unstable) if s["has"][SIM]]
    held = [bool(unstable[i]["held"]) for i in rows]
    assert any(held) and not all(held)  # seed 12: 2 of 7 first grasps hold
    for i in rows:
        if unstable[i]["held"]:
            np.testing.assert_array_equal(unstable[i]["image"], kept[i]["image"])
            assert unstable[i]["sim_displacement"] == kept[i]["sim_displacement"]
        else:
            assert not np.array_equal(unstable[i]["theta"], kept[i]["theta"])
    for a, b in zip(kept, unstable, strict=True):  # the other kinds are not simulated
        if not a["has"][SIM]:
            np.testing.assert_array_equal(a["image"], b["image"])


def test_an_unknown_backend_is_named_before_anything_is_written(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "ds"), "--n", "2", "--backend", "nope"]) == 2
    assert "unknown physics backend 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
