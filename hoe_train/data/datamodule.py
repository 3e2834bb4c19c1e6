"""Training data: canonical-format sources mixed with weights, augmented, batched (Lightning).

``TrainingSamples`` turns one canonical dataset into tensors (image uint8 (3, 256, 256), masks
bool (256, 256), the float32 fields of ``schema.FIELDS``, ``has`` bool (8,)); absent
annotations stay NaN, and the loss masks them per sample. ``HOEDataModule`` mixes sources: each
epoch draws ``epoch_size`` samples, a source with probability proportional to its weight, then a
sample of it uniformly (with replacement, seeded), so small datasets are not drowned by large
ones. Validation uses each source's own validation set, unaugmented.

Augmentation runs in the loader workers (``augment_on="loader"``) or on the training device
(``"device"``): the workers then only draw each sample's parameters and the batch carries them
(``aug_*`` keys, :mod:`hoe_train.data.augment`) to :class:`~hoe_train.training.module.HOEModule`,
which applies them batched before its step. The same draw gets the same parameters either way.

Under DDP (``world_size`` processes) every rank draws the same global sequence of an epoch
(seeded by (seed, epoch)) and keeps every ``world_size``-th draw from its ``rank`` on, so the
shares are disjoint, together they are the single-process draw (less its last
``epoch_size mod world_size`` draws, so that every rank has as many), and step ``j`` of the
ranks with per-rank batch ``b`` sees exactly the draws of step ``j`` of one process with batch
``world_size * b``. A draw's augmentation depends on its global index only, not on the rank or
the loader worker that makes it. Validation is strided the same way, without padding (so no
sample counts twice; ranks may get one sample fewer).

A training loader (:class:`ResumableLoader`) keeps its place in the epoch: Lightning saves its
``state_dict`` in every checkpoint (the epoch and the global draws consumed), and a resumed run
skips those draws, so an interrupted and resumed run sees the same sequence of samples as an
uninterrupted one, under DDP and with loader workers too.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from .augment import AugmentConfig, augment_sample, draw_augmentation
from .schema import FIELDS
from .shards import CanonicalDataset

__all__ = ["TrainingSamples", "MixedSamples", "MixedSampler", "ShardSampler", "ResumableLoader",
           "Source", "HOEDataModule", "collate", "AUGMENT_ON"]

AUGMENT_ON = ("loader", "device")

_TENSOR_FIELDS = tuple(FIELDS)


class TrainingSamples(Dataset):
    """One canonical dataset as training tensors. ``__getitem__`` takes an index, or a key
    ``(index, epoch, draw)`` from :class:`MixedSampler`: the augmentation of that draw comes
    from rng((seed, epoch, draw)), so a run (and a resumed run) sees the same samples.
    augment_on: "loader" applies it here, "device" only attaches the drawn parameters (the
    ``aug_*`` keys) for :func:`~hoe_train.data.augment.apply_augmentation`."""

    def __init__(self, root, *, augment: AugmentConfig | None = None, seed: int = 0,
                 name: str = "", augment_on: str = "loader"):
        if augment_on not in AUGMENT_ON:
            raise ValueError(f"TrainingSamples: augment_on={augment_on!r}: expected one of "
                             f"{AUGMENT_ON}")
        self.augment_on = augment_on
        self.root = root
        self.data = CanonicalDataset(root)
        self.augment = augment
        self.seed = int(seed)
        self.name = name or str(root)
        self._rest_palm = None

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, key) -> dict:
        i, epoch, draw = (int(key), 0, int(key)) if np.ndim(key) == 0 else map(int, key)
        raw = self.data[i]
        # Copies: the shards are read-only memory maps, and torch wants writable memory.
        s = {k: torch.from_numpy(np.array(raw[k])) for k in _TENSOR_FIELDS}
        s["image"] = s["image"].permute(2, 0, 1).contiguous()  # (3, H, W) uint8
        if self.augment is not None and self.augment_on == "device":
            s.update(draw_augmentation(self.augment,
                                       np.random.default_rng((self.seed, epoch, draw))))
        elif self.augment is not None:
            if self._rest_palm is None:
                from ..hand.template import default_template

                self._rest_palm = torch.tensor(default_template().rest_rotations[0],
                                               dtype=torch.float32)
            rng = np.random.default_rng((self.seed, epoch, draw))
            s = augment_sample(s, self.augment, rng, self._rest_palm)
        return s


class MixedSamples(Dataset):
    """Several :class:`TrainingSamples` behind keys ``(source, index, epoch, draw)``."""

    def __init__(self, parts: Sequence[TrainingSamples]):
        self.parts = list(parts)

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def __getitem__(self, key) -> dict:
        src, i, epoch, draw = map(int, key)
        return self.parts[src][(i, epoch, draw)]


class MixedSampler(torch.utils.data.Sampler):
    """Per epoch ``num_samples`` draws: a source with probability proportional to its weight,
    then one of its samples uniformly; the draws depend only on (seed, epoch). Lightning calls
    :meth:`set_epoch` at every epoch.

    rank, world_size: this process's share under DDP: the draws ``rank, rank + world_size,
    ...`` of the epoch's global sequence, ``num_samples // world_size`` of them on every rank
    (the last ``num_samples mod world_size`` draws are left out). Keys keep the global draw
    index, so a draw is augmented alike whichever rank makes it.

    ``skip``: global draws of the current epoch already consumed (a resumed run's, set by
    :meth:`ResumableLoader.load_state_dict`): iterations of this epoch start at draw ``skip``
    (this rank's draws ``skip + rank, skip + rank + world_size, ...``); :meth:`set_epoch` to
    another epoch clears it. ``len`` stays the whole epoch's share, as Lightning counts the
    resumed epoch's batches from its start.
    """

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], num_samples: int,
                 seed: int = 0, *, rank: int = 0, world_size: int = 1):
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"MixedSampler: rank {rank} outside world size {world_size}")
        if int(num_samples) < int(world_size):
            raise ValueError(f"MixedSampler: {num_samples} samples per epoch cannot be shared "
                             f"by {world_size} ranks")
        self.sizes = [int(n) for n in sizes]
        w = np.asarray(weights, dtype=np.float64)
        self.p = w / w.sum()
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.epoch = 0
        self.skip = 0

    def set_epoch(self, epoch: int) -> None:
        if int(epoch) != self.epoch:
            self.skip = 0
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples // self.world_size

    def __iter__(self):
        rng = np.random.default_rng((self.seed, self.epoch))
        src = rng.choice(len(self.sizes), size=self.num_samples, p=self.p)
        u = rng.random(self.num_samples)
        end = len(self) * self.world_size
        for draw in range(self.skip + self.rank, end, self.world_size):
            s = src[draw]
            yield (int(s), int(u[draw] * self.sizes[s]), self.epoch, draw)


class ShardSampler(torch.utils.data.Sampler):
    """Indices ``rank, rank + world_size, ...`` of ``range(n)``: a rank's share of an
    evaluation set, every index on exactly one rank, no padding (unlike
    ``DistributedSampler``, whose repeated samples would bias the metrics)."""

    def __init__(self, n: int, *, rank: int = 0, world_size: int = 1):
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"ShardSampler: rank {rank} outside world size {world_size}")
        self.n, self.rank, self.world_size = int(n), int(rank), int(world_size)

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world_size))

    def __iter__(self):
        return iter(range(self.rank, self.n, self.world_size))


class ResumableLoader(DataLoader):
    """A ``DataLoader`` over a :class:`MixedSampler` that keeps its place in the epoch through
    Lightning's stateful-loader interface (the fit loop stores :meth:`state_dict` in every
    checkpoint and gives it back to :meth:`load_state_dict` on resume, before iterating).

    The state is ``{"epoch", "draws"}``: the epoch under way and the global draws of it
    consumed (batches handed out x ``batch_size`` x the sampler's ``world_size``, so a resume on
    another number of ranks continues at the same draw). On resume the sampler skips them: the
    skipped samples are not loaded. An iteration reads the sampler's epoch at its first batch
    (after Lightning's ``set_epoch``), so workers never prefetch another epoch's draws. A
    checkpoint written after an error inside a step counts that step's batch as consumed
    (Ctrl-C and SIGTERM stop between steps, so their checkpoints are exact)."""

    def __init__(self, dataset, *, sampler: MixedSampler, **kwargs):
        if not isinstance(sampler, MixedSampler):
            raise TypeError(f"ResumableLoader: sampler must be a MixedSampler, got "
                            f"{type(sampler).__name__}")
        super().__init__(dataset, sampler=sampler, **kwargs)
        self._epoch, self._start, self._yielded = None, 0, 0  # the iteration under way

    def __iter__(self):
        s = self.sampler  # the body runs at the first batch, after set_epoch
        self._epoch, self._start, self._yielded = s.epoch, s.skip, 0
        for batch in super().__iter__():
            self._yielded += 1
            yield batch

    def state_dict(self) -> dict:
        """``{"epoch", "draws"}``: the epoch and the global draws of it consumed so far."""
        s = self.sampler
        if self._epoch != s.epoch:  # this epoch not begun yet
            return {"epoch": s.epoch, "draws": s.skip}
        return {"epoch": self._epoch,
                "draws": self._start + self._yielded * self.batch_size * s.world_size}

    def load_state_dict(self, state: dict) -> None:
        """Continue at ``state`` (from :meth:`state_dict`): the next iteration of its epoch
        starts after its consumed draws."""
        try:
            epoch, draws = int(state["epoch"]), int(state["draws"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"ResumableLoader: the checkpoint's loader state {state!r}: "
                             "expected {'epoch': int, 'draws': int}") from exc
        if epoch < 0 or not 0 <= draws <= self.sampler.num_samples:
            raise ValueError(f"ResumableLoader: the checkpoint's loader state {state!r}: "
                             f"expected epoch >= 0 and 0 <= draws <= "
                             f"{self.sampler.num_samples} (the epoch's draws)")
        self.sampler.epoch, self.sampler.skip = epoch, draws
        self._epoch = None


def collate(samples: Sequence[dict]) -> dict:
    """Stack a list of samples into a batch dict of tensors."""
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


@dataclasses.dataclass(frozen=True)
class Source:
    """A training source: ``train`` and ``val`` canonical-format folders, a mixing weight."""

    name: str
    train: str
    val: str | None
    weight: float = 1.0


class HOEDataModule:
    """The datamodule (a plain class with Lightning's hooks, so it imports without Lightning).

    sources: the mixed sources; batch_size per device (per DDP rank: the global batch is
    ``world_size * batch_size``); workers: loader processes (per rank); epoch_size: samples
    drawn per epoch over all ranks (default: the sum of the sources' sizes). The loaders take
    the rank and world size (``Trainer.global_rank``, ``Trainer.world_size``) and shard
    themselves, so Lightning's sampler replacement must be off
    (``Trainer(use_distributed_sampler=False)``) when ``world_size > 1``. augment_on:
    "loader" or "device" (see the module docstring; with "device" the training batches must
    go through :func:`~hoe_train.data.augment.apply_augmentation`, as ``HOEModule`` does).
    """

    def __init__(self, sources: Sequence[Source], *, batch_size: int = 32, workers: int = 2,
                 epoch_size: int | None = None, augment: AugmentConfig | None = None,
                 seed: int = 0, pin_memory: bool = False, augment_on: str = "loader"):
        if augment_on not in AUGMENT_ON:
            raise ValueError(f"HOEDataModule: augment_on={augment_on!r}: expected one of "
                             f"{AUGMENT_ON}")
        self.augment_on = augment_on
        if not sources:
            raise ValueError("HOEDataModule: no training sources given")
        for s in sources:
            if not s.weight > 0:
                raise ValueError(f"HOEDataModule: source {s.name!r} has weight {s.weight}; "
                                 "weights must be positive")
        self.sources = list(sources)
        self.batch_size = int(batch_size)
        self.workers = int(workers)
        self.epoch_size = epoch_size
        self.augment = augment
        self.seed = int(seed)
        self.pin_memory = pin_memory
        self._train = None
        self._val = None

    def setup(self, stage: str | None = None) -> None:
        if self._train is None:
            parts = [TrainingSamples(s.train, augment=self.augment, seed=self.seed + 7919 * i,
                                     name=s.name, augment_on=self.augment_on)
                     for i, s in enumerate(self.sources)]
            self._train = MixedSamples(parts)
            self._sizes = [len(p) for p in parts]
            vals = [TrainingSamples(s.val, name=s.name) for s in self.sources if s.val]
            self._val = torch.utils.data.ConcatDataset(vals) if vals else None

    def _loader(self, ds, sampler, *, drop_last: bool, kind=DataLoader) -> DataLoader:
        return kind(ds, batch_size=self.batch_size, sampler=sampler, shuffle=False,
                    num_workers=self.workers, collate_fn=collate, pin_memory=self.pin_memory,
                    persistent_workers=self.workers > 0, drop_last=drop_last)

    def train_dataloader(self, *, rank: int = 0, world_size: int = 1) -> ResumableLoader:
        """This rank's share of every epoch's draws, in batches of ``batch_size`` (an
        incomplete last batch is dropped); resumable mid-epoch (:class:`ResumableLoader`)."""
        self.setup()
        n = self.epoch_size or sum(self._sizes)
        sampler = MixedSampler(self._sizes, [s.weight for s in self.sources], n, self.seed,
                               rank=rank, world_size=world_size)
        return self._loader(self._train, sampler, drop_last=True, kind=ResumableLoader)

    def val_dataloader(self, *, rank: int = 0, world_size: int = 1) -> DataLoader | list:
        """This rank's share (:class:`ShardSampler`) of the validation sets, in order."""
        self.setup()
        if self._val is None:
            return []
        sampler = ShardSampler(len(self._val), rank=rank, world_size=world_size)
        return self._loader(self._val, sampler, drop_last=False)
