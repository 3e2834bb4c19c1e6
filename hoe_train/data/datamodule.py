"""Training data: canonical-format sources mixed with weights, augmented, batched (Lightning).

``TrainingSamples`` turns one canonical dataset into tensors (image uint8 (3, 256, 256), masks
bool (256, 256), the float32 fields of ``schema.FIELDS``, ``has`` bool (7,)); absent
annotations stay NaN, and the loss masks them per sample. ``HOEDataModule`` mixes sources: each
epoch draws ``epoch_size`` samples, a source with probability proportional to its weight, then a
sample of it uniformly (with replacement, seeded), so small datasets are not drowned by large
ones. Validation uses each source's own validation set, unaugmented.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from .augment import AugmentConfig, augment_sample
from .schema import FIELDS
from .shards import CanonicalDataset

__all__ = ["TrainingSamples", "MixedSamples", "MixedSampler", "Source", "HOEDataModule",
           "collate"]

_TENSOR_FIELDS = tuple(FIELDS)


class TrainingSamples(Dataset):
    """One canonical dataset as training tensors. ``__getitem__`` takes an index, or a key
    ``(index, epoch, draw)`` from :class:`MixedSampler`: the augmentation of that draw comes
    from rng((seed, epoch, draw)), so a run (and a resumed run) sees the same samples."""

    def __init__(self, root, *, augment: AugmentConfig | None = None, seed: int = 0,
                 name: str = ""):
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
        if self.augment is not None:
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
    :meth:`set_epoch` at every epoch (and wraps this sampler per rank under DDP)."""

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], num_samples: int,
                 seed: int = 0):
        self.sizes = [int(n) for n in sizes]
        w = np.asarray(weights, dtype=np.float64)
        self.p = w / w.sum()
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self):
        rng = np.random.default_rng((self.seed, self.epoch))
        src = rng.choice(len(self.sizes), size=self.num_samples, p=self.p)
        u = rng.random(self.num_samples)
        for draw, (s, x) in enumerate(zip(src, u, strict=True)):
            yield (int(s), int(x * self.sizes[s]), self.epoch, draw)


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

    sources: the mixed sources; batch_size per device; workers: loader processes;
    epoch_size: samples drawn per epoch (default: the sum of the sources' sizes).
    """

    def __init__(self, sources: Sequence[Source], *, batch_size: int = 32, workers: int = 2,
                 epoch_size: int | None = None, augment: AugmentConfig | None = None,
                 seed: int = 0, pin_memory: bool = False):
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
                                     name=s.name) for i, s in enumerate(self.sources)]
            self._train = MixedSamples(parts)
            self._sizes = [len(p) for p in parts]
            vals = [TrainingSamples(s.val, name=s.name) for s in self.sources if s.val]
            self._val = torch.utils.data.ConcatDataset(vals) if vals else None

    def _loader(self, ds, sampler=None) -> DataLoader:
        return DataLoader(ds, batch_size=self.batch_size, sampler=sampler, shuffle=False,
                          num_workers=self.workers, collate_fn=collate,
                          pin_memory=self.pin_memory, persistent_workers=self.workers > 0,
                          drop_last=sampler is not None)

    def train_dataloader(self) -> DataLoader:
        self.setup()
        n = self.epoch_size or sum(self._sizes)
        sampler = MixedSampler(self._sizes, [s.weight for s in self.sources], n, self.seed)
        return self._loader(self._train, sampler=sampler)

    def val_dataloader(self) -> DataLoader | list:
        self.setup()
        return self._loader(self._val) if self._val is not None else []
