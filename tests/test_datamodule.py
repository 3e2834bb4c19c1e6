"""Training data: label-consistent augmentation, the mixing sampler and batches."""

import numpy as np
import pytest
import torch

from hoe_train.data.augment import AUG_KEYS, AugmentConfig, apply_augmentation, augment_sample
from hoe_train.data.datamodule import HOEDataModule, MixedSampler, Source, TrainingSamples
from hoe_train.data.schema import FLAGS
from hoe_train.hand.model import HandModel


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from hoe_train.data.synth_cli import write_synthetic

    root = tmp_path_factory.mktemp("dm") / "synth"
    write_synthetic(root, 12, seed=5, batch_size=12, progress=False)
    return root


def _project(K, x):
    p = x @ K.T
    return p[..., :2] / p[..., 2:]


def test_augmentation_keeps_labels_consistent(synth):
    ds = TrainingSamples(synth)
    rest = HandModel().rest_rotations[0].float()
    cfg = AugmentConfig(rotation=0.5, scale=1.3, shift=20.0, p_geometric=1.0)
    checked = 0
    for i in range(len(ds)):
        s = ds[i]
        if not s["has"][FLAGS.index("hand_ellipsoids")]:
            continue
        a = augment_sample({k: v.clone() for k, v in s.items()}, cfg,
                           np.random.default_rng(i), rest)
        # 2D labels are the projections of the rolled 3D labels through the new K.
        torch.testing.assert_close(_project(a["K"].double(), a["joints_3d"].double()),
                                   a["joints_2d"].double(), atol=2e-3, rtol=0)
        # The ground-truth state still reproduces the stored ellipsoids.
        st = HandModel().double()(a["beta"][None].double(), a["theta"][None].double(),
                                  a["phi"][None].double() if s["has"][FLAGS.index(
                                      "object_pose")] else None,
                                  translation=a["palm_centre"][None].double())
        torch.testing.assert_close(st.centres[0, 1:], a["centres"][1:].double(), atol=1e-5,
                                   rtol=0)
        torch.testing.assert_close(st.rotations[0, 1:], a["rotations"][1:].double(),
                                   atol=1e-5, rtol=0)
        # The hand mask moved with the joints: most visible joints fall on it.
        uv = a["joints_2d"].round().long()
        inside = (uv >= 0).all(1) & (uv < 256).all(1)
        on = a["hand_mask"][uv[inside, 1], uv[inside, 0]].float().mean()
        assert on > 0.5
        checked += 1
    assert checked >= 3


def test_colour_only_keeps_geometry(synth):
    s = TrainingSamples(synth)[0]
    a = augment_sample({k: v.clone() for k, v in s.items()}, AugmentConfig(p_geometric=0.0),
                       np.random.default_rng(0), torch.eye(3))
    for k in ("K", "joints_2d", "hand_mask"):
        torch.testing.assert_close(a[k], s[k], equal_nan=True)
    assert not torch.equal(a["image"], s["image"])


def test_mixed_sampler_weights_and_determinism():
    sm = MixedSampler([10, 1000], [3.0, 1.0], 4000, seed=1)
    draws = list(sm)
    share = np.mean([d[0] == 0 for d in draws])
    assert abs(share - 0.75) < 0.03
    assert all(0 <= d[1] < (10, 1000)[d[0]] for d in draws)
    assert draws == list(sm)
    sm.set_epoch(1)
    assert draws != list(sm)


def test_batches(synth):
    dm = HOEDataModule([Source("synthetic", str(synth), str(synth))], batch_size=4, workers=0,
                       augment=AugmentConfig(), epoch_size=8)
    batches = list(dm.train_dataloader())
    assert len(batches) == 2
    b = batches[0]
    assert b["image"].shape == (4, 3, 256, 256) and b["image"].dtype == torch.uint8
    assert b["joints_3d"].shape == (4, 21, 3) and b["has"].shape == (4, len(FLAGS))
    assert len(list(dm.val_dataloader())) == 3
    with pytest.raises(ValueError, match="weight"):
        HOEDataModule([Source("x", str(synth), None, weight=0.0)])


def _dm(synth, augment_on):
    return HOEDataModule([Source("synthetic", str(synth), str(synth))], batch_size=6, workers=0,
                         augment=AugmentConfig(p_geometric=0.7), epoch_size=12, seed=2,
                         augment_on=augment_on)


def test_device_augmentation_gives_the_loaders_samples(synth):
    """augment_on="device": the loader only draws the parameters; applied to the batch they give
    the loader-side augmentation of the same draws (to rounding of the warped pixels)."""
    rest = HandModel().rest_rotations[0].float()
    loader = list(_dm(synth, "loader").train_dataloader())
    device = list(_dm(synth, "device").train_dataloader())
    assert len(loader) == len(device) == 2
    geometric = 0
    for a, pending in zip(loader, device, strict=True):
        assert set(AUG_KEYS) <= set(pending) and not set(AUG_KEYS) & set(a)
        geometric += int(pending["aug_geometric"].sum())
        b = apply_augmentation(pending, rest)
        assert b.keys() == a.keys() and AUG_KEYS[0] in pending  # the input is not consumed
        for k in a:
            if a[k].dtype == torch.bool:
                assert torch.equal(a[k], b[k]), k
            elif k == "image":
                diff = (a[k].int() - b[k].int()).abs()
                assert diff.max() <= 2 and diff.float().mean() < 1e-3
            else:
                torch.testing.assert_close(b[k], a[k], atol=1e-4, rtol=1e-5, equal_nan=True)
    assert 0 < geometric < 12  # both kinds of sample were in the batches


def test_device_augmentation_runs_in_float32_under_autocast(synth):
    rest = HandModel().rest_rotations[0].float()
    pending = next(iter(_dm(synth, "device").train_dataloader()))
    plain = apply_augmentation(pending, rest)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        auto = apply_augmentation(pending, rest)
    for k in plain:
        assert auto[k].dtype == plain[k].dtype, k
        torch.testing.assert_close(auto[k], plain[k], equal_nan=True, atol=0, rtol=0)


def test_bad_augment_on_is_named(synth):
    with pytest.raises(ValueError, match="augment_on='gpu'"):
        _dm(synth, "gpu")
    with pytest.raises(ValueError, match="augment_on='gpu'"):
        TrainingSamples(synth, augment_on="gpu")


@pytest.mark.cuda
def test_device_augmentation_on_cuda_matches_cpu(synth):
    rest = HandModel().rest_rotations[0].float()
    pending = next(iter(_dm(synth, "device").train_dataloader()))
    cpu = apply_augmentation(pending, rest)
    gpu = apply_augmentation({k: v.cuda() for k, v in pending.items()}, rest.cuda())
    for k in cpu:
        if k == "image":
            assert (cpu[k].int() - gpu[k].cpu().int()).abs().max() <= 2
        elif cpu[k].dtype == torch.bool:
            assert (cpu[k] != gpu[k].cpu()).float().mean() < 1e-3, k
        else:
            torch.testing.assert_close(gpu[k].cpu(), cpu[k], atol=1e-4, rtol=1e-5,
                                       equal_nan=True)


def test_a_roll_drops_the_simulation_verdict(synth):
    """Gravity stays +Y of the rolled camera: a rolled sample is another physical scene, whose
    verdict was not simulated (flag cleared, held False, NaN); colour-only and unrolled samples
    keep theirs."""
    ds = TrainingSamples(synth)
    sim = FLAGS.index("simulation")
    rows = [i for i in range(len(ds)) if ds[i]["has"][sim] and ds[i]["held"]]
    assert rows
    s = ds[rows[0]]
    rest = HandModel().rest_rotations[0].float()
    rolled = augment_sample({k: v.clone() for k, v in s.items()},
                            AugmentConfig(rotation=0.5, p_geometric=1.0),
                            np.random.default_rng(0), rest)
    assert not rolled["has"][sim] and not rolled["held"]
    assert torch.isnan(rolled["sim_displacement"]) and torch.isnan(rolled["stability_cost"])
    same = augment_sample({k: v.clone() for k, v in s.items()}, AugmentConfig(p_geometric=0.0),
                          np.random.default_rng(0), rest)
    assert same["has"][sim] and same["held"]
    assert torch.equal(same["sim_displacement"], s["sim_displacement"])


class _Keys(torch.utils.data.Dataset):
    """Each sample is its sampler key (source, index, epoch, draw), so batches show the order."""

    def __len__(self):
        return 40

    def __getitem__(self, key):
        return {"key": torch.tensor(key)}


def _keys_loader(rank=0, world=1, workers=0, batch=2, n=22):
    from hoe_train.data.datamodule import ResumableLoader, collate

    sampler = MixedSampler([30, 10], [1.0, 1.0], n, seed=4, rank=rank, world_size=world)
    return ResumableLoader(_Keys(), sampler=sampler, batch_size=batch, collate_fn=collate,
                           num_workers=workers, persistent_workers=workers > 0, drop_last=True)


def _epoch(loader, epoch, stop=None):
    """The draw indices of ``loader``'s batches of ``epoch`` (the first ``stop`` batches),
    with set_epoch called after iter() as Lightning's fit loop does on a resume."""
    it = iter(loader)
    loader.sampler.set_epoch(epoch)
    out = []
    for batch in it:
        assert (batch["key"][:, 2] == epoch).all()
        out.append(batch["key"][:, 3].tolist())
        if stop is not None and len(out) == stop:
            break
    return out


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("world", [1, 2])
def test_interrupted_and_resumed_loader_sees_the_uninterrupted_draws(world, workers):
    """A loader stopped after k batches of an epoch and a fresh one given its state_dict (as
    Lightning restores a checkpoint: load, iter, set_epoch) hand out, together, the batches of
    an uninterrupted loader: on every rank, with workers, in the first epoch and a later one.
    Every rank's state is the same (Lightning saves rank zero's, every rank loads it)."""
    for epoch, k in ((0, 2), (1, 3), (1, 0)):
        full = [_epoch(_keys_loader(r, world, workers), epoch) for r in range(world)]
        states, rest = [], []
        for r in range(world):
            cut = _keys_loader(r, world, workers)
            if k:
                head = _epoch(cut, epoch, stop=k)
            else:  # stopped after Lightning's set_epoch, before the epoch's first batch
                cut.sampler.set_epoch(epoch)
                head = []
            assert head == full[r][:k]
            states.append(cut.state_dict())
            resumed = _keys_loader(r, world, workers)
            resumed.load_state_dict(states[-1])
            rest.append(_epoch(resumed, epoch))
            assert head + rest[-1] == full[r], (epoch, k, r)
            assert len(resumed) == len(full[r])  # Lightning counts the epoch from its start
        assert states == [{"epoch": epoch, "draws": k * 2 * world}] * world


def test_resumed_loader_on_fewer_ranks_continues_at_the_same_draw():
    """A state saved by two ranks (batch 2 each) and loaded by one process: it continues at
    the next global draw of the epoch."""
    cut = _keys_loader(0, 2)
    _epoch(cut, 1, stop=2)
    one = _keys_loader()
    one.load_state_dict(cut.state_dict())
    flat = [d for b in _epoch(one, 1) for d in b]
    assert flat[0] == 8 and flat == list(range(8, 8 + len(flat)))


def test_resumed_loader_state_of_a_finished_epoch_starts_the_next_one_whole():
    cut = _keys_loader()
    whole = _epoch(cut, 0)
    state = cut.state_dict()
    assert state == {"epoch": 0, "draws": len(whole) * 2}
    resumed = _keys_loader()
    resumed.load_state_dict(state)
    assert _epoch(resumed, 1) == _epoch(_keys_loader(), 1)
    assert resumed.state_dict() == {"epoch": 1, "draws": 2 * len(whole)}


def test_a_loader_reads_its_epoch_at_the_first_batch():
    """Lightning calls set_epoch after creating a resumed epoch's iterator; loader workers
    prefetch indices as soon as the iterator exists, so it must not draw before then."""
    assert _epoch(_keys_loader(workers=2), 3)  # _epoch checks every key's epoch


def test_a_bad_loader_state_is_named():
    loader = _keys_loader()
    with pytest.raises(ValueError, match="loader state .*expected"):
        loader.load_state_dict({"epoch": 0})
    with pytest.raises(ValueError, match="draws <= 22"):
        loader.load_state_dict({"epoch": 0, "draws": 23})
