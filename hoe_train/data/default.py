"""The default training data: the built-in synthetic set, generated on first use into a cache
folder and reused afterwards, so that ``python train.py stage=1`` runs on a fresh machine."""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path

from .schema import SCHEMA_VERSION
from .shards import DatasetError, validate_dataset

__all__ = ["ensure_synthetic"]

_STAMP = "synthetic.json"


def ensure_synthetic(cache_dir, n: int = 2048, seed: int = 0, *, workers: int = 1,
                     hand_only: float = 0.1, object_only: float = 0.1,
                     progress: bool = True, device: str = "cpu", batch_size: int = 32,
                     backend: str = "auto") -> Path:
    """The folder of a synthetic dataset with these settings under ``cache_dir``: reused when it
    exists and validates, else generated. Generation goes to a hidden temporary folder renamed
    into place at the end, so an interrupted run never leaves a dataset that looks complete.

    device: where grasps, rendering and the physics verdicts run ("cpu", "cuda[:k]", or "auto":
    CUDA when torch sees one); backend: the physics backend of the verdicts (a registered name,
    or "auto": mujoco-warp on CUDA, else MuJoCo C). The cache is keyed by the settings and the
    resolved backend's name: the random draws come from CPU generators, so both devices make
    the same candidate grasps (up to float rounding), but which are kept depends on the
    engine's verdicts. batch_size: the generation
    batch; the samples depend on it (each batch draws from its own seed), so it is part of the
    key; on a GPU 256 is several times faster than the default 32, whose kernel launches
    dominate. The generator's version (``synthetic.GENERATOR_VERSION``) is part of the key too,
    so a cache made by an older generator is not taken for this one's."""
    if int(batch_size) < 1:
        raise ValueError(f"ensure_synthetic: batch_size must be >= 1, got {batch_size!r}")
    from ..physics.backend import resolve_backend
    from .synth_cli import resolve_device, write_synthetic
    from .synthetic import GENERATOR_VERSION

    device = resolve_device(device)
    engine, _ = resolve_backend(backend, device)
    params = {"schema_version": SCHEMA_VERSION, "generator_version": GENERATOR_VERSION, "n": n,
              "seed": seed, "hand_only": hand_only, "object_only": object_only,
              "batch_size": int(batch_size), "backend": engine}
    name = (f"synthetic-v{SCHEMA_VERSION}-g{GENERATOR_VERSION}-n{n}-seed{seed}-h{hand_only:g}"
            f"-o{object_only:g}-b{int(batch_size)}-{engine}")
    root = Path(cache_dir) / name
    if (root / _STAMP).is_file():
        try:
            if json.loads((root / _STAMP).read_text()) == params and validate_dataset(root) == n:
                return root
        except (DatasetError, json.JSONDecodeError):
            pass
        shutil.rmtree(root)  # stale or damaged: regenerate
    tmp = root.with_name(f".{name}.{uuid.uuid4().hex}.tmp")
    try:
        write_synthetic(tmp, n, seed=seed, workers=workers, hand_only=hand_only,
                        object_only=object_only, progress=progress, device=device,
                        batch_size=int(batch_size), backend=backend)
        (tmp / _STAMP).write_text(json.dumps(params))
        tmp.rename(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root
