"""Sharded storage of canonical samples: atomic shard writes, an index, a memory-mapped reader
and a validator.

Layout of a dataset folder::

    index.json            schema version, image size, flags, shards with their sample counts
    shard-00000/          one .npy per array field, stacked over the shard's samples (N, ...)
        image.npy ...     and strings.json (the string fields, one list per field)

A shard is written into a hidden temporary folder and renamed into place when complete, and the
index is rewritten (temporary file, then rename) after every shard: a shard folder either holds
a whole shard or does not exist, and an interrupted job leaves only complete shards listed. The
``.npy`` files are memory-mapped on read, so many loader workers share the page cache and a
sample costs one copy of its own bytes.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from ..atomic import write_text
from .schema import FIELDS, FLAGS, IMAGE_SIZE, SCHEMA_VERSION, STRINGS, SampleError, check_sample

__all__ = ["DatasetError", "ShardWriter", "CanonicalDataset", "validate_dataset", "INDEX",
           "new_index", "read_index", "write_index", "write_shard"]

INDEX = "index.json"


class DatasetError(ValueError):
    """A dataset folder that does not follow the format; the message names the file or sample."""


def _write_json_atomic(path: Path, data) -> None:
    write_text(path, json.dumps(data, indent=1))


def _read_index(root: Path) -> dict:
    path = root / INDEX
    if not path.is_file():
        raise DatasetError(f"{path}: no dataset index here (expected a folder written by "
                           "ShardWriter)")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    if index.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema_version {index.get('schema_version')!r}, this "
                           f"hoe_train reads version {SCHEMA_VERSION}")
    if not isinstance(index.get("shards"), list):
        raise DatasetError(f"{path}: key 'shards' must be a list")
    return index


def new_index(source: str = "") -> dict:
    """The index of an empty dataset (what :class:`ShardWriter` starts from)."""
    return {"schema_version": SCHEMA_VERSION, "image_size": IMAGE_SIZE, "flags": list(FLAGS),
            "source": source, "shards": []}


def read_index(root) -> dict:
    """The index of the dataset folder ``root``; :class:`DatasetError` if it is missing, not
    JSON, of another schema version, or without a ``shards`` list. Extra keys are kept (a
    writer may record its own state there, e.g. the converter's finished chunks)."""
    return _read_index(Path(root))


def write_index(root, index: dict) -> None:
    """Replace ``root``'s index with ``index`` atomically (temporary file, then rename)."""
    _write_json_atomic(Path(root) / INDEX, index)


def write_shard(root, name: str, samples: list[dict], *, staged: bool = False) -> Path:
    """Check ``samples`` against the schema and write them as the shard folder ``name``.

    The shard is written into a hidden temporary folder in ``root``; with ``staged=False``
    it is then renamed to ``root / name`` and that path is returned; with ``staged=True`` the
    temporary folder is returned and the caller publishes it (``os.replace(tmp, root / name)``)
    when its index entry is ready, e.g. in another process. Either way a folder named
    ``name`` only ever holds a whole shard. The index is not touched: list the shard
    (``{"name": name, "count": len(samples)}``) with :func:`write_index`.
    Raises :class:`~hoe_train.data.schema.SampleError` naming the sample for a bad sample,
    ValueError for an empty list or a duplicate sample_id, and DatasetError when ``root /
    name`` exists already.
    """
    root = Path(root)
    if not samples:
        raise ValueError(f"write_shard: shard {name!r} needs at least one sample")
    checked = [check_sample(s, where=f"sample {s.get('sample_id', '?')!r}") for s in samples]
    ids = [s["sample_id"] for s in checked]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"write_shard: shard {name!r} repeats sample_id(s) {dup[:5]}")
    final = root / name
    if final.exists():
        raise DatasetError(f"{final}: exists already; remove it or write elsewhere")
    tmp = _write_arrays(root, name, checked)
    if staged:
        return tmp
    try:
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _write_arrays(root: Path, name: str, checked: list[dict]) -> Path:
    """Checked samples as one shard in a new hidden temporary folder of ``root`` (returned);
    nothing is left behind if writing fails."""
    tmp = root / f".{name}.{uuid.uuid4().hex}.tmp"
    tmp.mkdir(parents=True)
    try:
        for field in FIELDS:
            np.save(tmp / f"{field}.npy", np.stack([s[field] for s in checked]))
        (tmp / "strings.json").write_text(json.dumps({k: [s[k] for s in checked]
                                                      for k in STRINGS}))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp


class ShardWriter:
    """Writes samples into ``root`` in shards of ``shard_size``.

    Use as a context manager: on a clean exit the last, partial shard is written; on an
    exception the buffered samples are dropped and only complete shards stay listed. With
    ``resume=True`` an existing dataset is extended (its shards kept, numbering continued);
    otherwise ``root`` must not already hold a dataset.
    """

    def __init__(self, root, *, shard_size: int = 1024, resume: bool = False,
                 source: str = "") -> None:
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {shard_size}")
        self.root = Path(root)
        self.shard_size = shard_size
        self.root.mkdir(parents=True, exist_ok=True)
        if (self.root / INDEX).exists():
            if not resume:
                raise DatasetError(f"{self.root / INDEX}: a dataset already exists here; pass "
                                   "resume=True to extend it or choose another folder")
            self.index = _read_index(self.root)
        else:
            self.index = {"schema_version": SCHEMA_VERSION, "image_size": IMAGE_SIZE,
                          "flags": list(FLAGS), "source": source, "shards": []}
            _write_json_atomic(self.root / INDEX, self.index)
        self._buffer: list[dict] = []
        self._ids = set()

    def add(self, sample: dict) -> None:
        """Check ``sample`` against the schema and buffer it; a full buffer becomes a shard."""
        where = f"sample {sample.get('sample_id', '?')!r}"
        checked = check_sample(sample, where=where)
        if checked["sample_id"] in self._ids:
            raise SampleError(f"{where}: sample_id already written in this run")
        self._ids.add(checked["sample_id"])
        self._buffer.append(checked)
        if len(self._buffer) >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        """Write the buffered samples as one shard (nothing if the buffer is empty)."""
        if not self._buffer:
            return
        name = f"shard-{len(self.index['shards']):05d}"
        final = self.root / name
        if final.exists():
            raise DatasetError(f"{final}: exists but is not in the index (left by another "
                               "writer?); remove it or write elsewhere")
        tmp = _write_arrays(self.root, name, self._buffer)
        try:
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.index["shards"].append({"name": name, "count": len(self._buffer)})
        _write_json_atomic(self.root / INDEX, self.index)
        self._buffer = []

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._buffer = []  # an interrupted shard is never written


class CanonicalDataset:
    """Random access to a dataset folder: ``ds[i]`` is one sample as a dict of numpy arrays
    (copies) and strings. Files are opened lazily per process, so it is safe to hand to
    ``torch.utils.data.DataLoader`` workers."""

    def __init__(self, root) -> None:
        self.root = Path(root)
        self.index = _read_index(self.root)
        counts = [int(s["count"]) for s in self.index["shards"]]
        self._starts = np.cumsum([0, *counts])
        self._arrays: dict[int, dict[str, np.ndarray]] = {}
        self._strings: dict[int, dict[str, list[str]]] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _shard(self, k: int):
        if self._pid != os.getpid():  # a forked worker: open its own maps
            self._arrays, self._strings, self._pid = {}, {}, os.getpid()
        if k not in self._arrays:
            folder = self.root / self.index["shards"][k]["name"]
            self._arrays[k] = {f: np.load(folder / f"{f}.npy", mmap_mode="r") for f in FIELDS}
            self._strings[k] = json.loads((folder / "strings.json").read_text())
        return self._arrays[k], self._strings[k]

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} is outside the dataset of {len(self)}")
        i %= len(self)
        k = int(np.searchsorted(self._starts, i, side="right")) - 1
        arrays, strings = self._shard(k)
        j = i - int(self._starts[k])
        out = {f: np.array(a[j]) for f, a in arrays.items()}
        out.update({s: strings[s][j] for s in STRINGS})
        return out


def validate_dataset(root) -> int:
    """Check a dataset folder completely; returns the number of samples.

    Raises :class:`DatasetError` at the first problem, naming the file, or the shard, position
    and sample_id with the field and the rule (shapes, dtypes, units and ranges of
    :func:`~hoe_train.data.schema.check_sample`, unique ids, counts matching the index).
    """
    root = Path(root)
    index = _read_index(root)
    seen: set[str] = set()
    total = 0
    for entry in index["shards"]:
        folder = root / str(entry.get("name"))
        if not folder.is_dir():
            raise DatasetError(f"{folder}: listed in {root / INDEX} but missing")
        try:
            arrays = {f: np.load(folder / f"{f}.npy", mmap_mode="r") for f in FIELDS}
            strings = json.loads((folder / "strings.json").read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(f"{folder}: unreadable shard ({e})") from e
        count = int(entry["count"])
        for name, (dtype, shape) in FIELDS.items():
            a = arrays[name]
            if a.dtype != dtype or a.shape != (count, *shape):
                raise DatasetError(f"{folder / (name + '.npy')}: expected {dtype} "
                                   f"{(count, *shape)}, got {a.dtype} {a.shape}")
        for s in STRINGS:
            if len(strings.get(s, [])) != count:
                raise DatasetError(f"{folder / 'strings.json'}: '{s}' must list {count} values")
        for j in range(count):
            sample = {f: arrays[f][j] for f in FIELDS}
            sample.update({s: strings[s][j] for s in STRINGS})
            where = f"{folder.name}[{j}] (sample_id {sample['sample_id']!r})"
            try:
                check_sample(sample, where=where)
            except SampleError as e:
                raise DatasetError(str(e)) from e
            if sample["sample_id"] in seen:
                raise DatasetError(f"{where}: duplicate sample_id")
            seen.add(sample["sample_id"])
        total += count
    return total
