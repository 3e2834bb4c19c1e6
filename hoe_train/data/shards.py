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
from .schema import (
    FIELDS,
    FLAGS,
    IMAGE_SIZE,
    SCHEMA_VERSION,
    STRINGS,
    SampleError,
    check_columns,
    check_sample,
    check_samples,
)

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
    columns = check_samples(samples)
    ids = columns["sample_id"]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"write_shard: shard {name!r} repeats sample_id(s) {dup[:5]}")
    final = root / name
    if final.exists():
        raise DatasetError(f"{final}: exists already; remove it or write elsewhere")
    tmp = _write_arrays(root, name, [columns])
    if staged:
        return tmp
    try:
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _write_arrays(root: Path, name: str, chunks: list[dict]) -> Path:
    """Checked column chunks (each array field (n_i, ...), each string field a list of n_i) as
    one shard of their rows in order, in a new hidden temporary folder of ``root`` (returned);
    nothing is left behind if writing fails. Each ``.npy`` file is its header and then the
    chunks' bytes one after the other, so the chunks are never concatenated in memory (at a
    GPU generator's rates, a copy of every image costs as much as the write)."""
    tmp = root / f".{name}.{uuid.uuid4().hex}.tmp"
    tmp.mkdir(parents=True)
    n = sum(len(c["sample_id"]) for c in chunks)
    try:
        for field, (dtype, shape) in FIELDS.items():
            with open(tmp / f"{field}.npy", "wb") as f:
                np.lib.format.write_array_header_1_0(
                    f, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                        "shape": (n, *shape)})
                for c in chunks:
                    f.write(memoryview(np.ascontiguousarray(c[field], dtype=dtype)).cast("B"))
        (tmp / "strings.json").write_text(json.dumps({k: [v for c in chunks for v in c[k]]
                                                      for k in STRINGS}))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp


def _take(chunks: list[dict], n: int) -> tuple[list[dict], list[dict]]:
    """The chunks holding the first ``n`` rows of a list of column chunks (the last one split
    if need be), and the chunks left."""
    head, rest, got = [], list(chunks), 0
    while got < n:
        c = rest.pop(0)
        m = len(c["sample_id"])
        if got + m > n:  # split this chunk
            k = n - got
            head.append({f: v[:k] for f, v in c.items()})
            rest.insert(0, {f: v[k:] for f, v in c.items()})
            m = k
        else:
            head.append(c)
        got += m
    return head, rest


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
        self._chunks: list[dict] = []  # checked columns, waiting for a full shard
        self._buffered = 0
        self._ids = set()

    def add(self, sample: dict) -> None:
        """Check ``sample`` against the schema and buffer it; a full buffer becomes a shard."""
        where = f"sample {sample.get('sample_id', '?')!r}"
        checked = check_sample(sample, where=where)
        columns = {f: checked[f][None] for f in FIELDS}
        columns.update({s: [checked[s]] for s in STRINGS})
        self._buffer_columns(columns, lambda i: where)

    def add_many(self, samples: list[dict]) -> None:
        """:meth:`add` for a list of samples, checked as one batch (``check_samples``)."""
        if samples:
            self._buffer_columns(check_samples(samples), None)

    def add_columns(self, columns: dict) -> None:
        """:meth:`add` for samples stacked field by field (``check_columns``'s input: each
        array field (N, *shape), each string field a list of N); the arrays are kept, not
        copied, when they have the schema's dtypes: do not change them afterwards."""
        self._buffer_columns(check_columns(columns), None)

    def _buffer_columns(self, columns: dict, where) -> None:
        ids = columns["sample_id"]
        fresh = set(ids)
        if len(fresh) != len(ids) or not fresh.isdisjoint(self._ids):
            seen = set(self._ids)
            for i, sid in enumerate(ids):
                if sid in seen:
                    name = where(i) if where else f"sample {sid!r}"
                    raise SampleError(f"{name}: sample_id already written in this run")
                seen.add(sid)
        self._ids |= fresh
        self._chunks.append(columns)
        self._buffered += len(ids)
        while self._buffered >= self.shard_size:
            self._write_shard(self.shard_size)

    def flush(self) -> None:
        """Write the buffered samples as one shard (nothing if the buffer is empty)."""
        if self._buffered:
            self._write_shard(self._buffered)

    def _write_shard(self, n: int) -> None:
        name = f"shard-{len(self.index['shards']):05d}"
        final = self.root / name
        if final.exists():
            raise DatasetError(f"{final}: exists but is not in the index (left by another "
                               "writer?); remove it or write elsewhere")
        head, rest = _take(self._chunks, n)
        tmp = _write_arrays(self.root, name, head)
        try:
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.index["shards"].append({"name": name, "count": n})
        _write_json_atomic(self.root / INDEX, self.index)
        self._chunks, self._buffered = rest, self._buffered - n

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._chunks, self._buffered = [], 0  # an interrupted shard is never written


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
        def where(j: int, folder=folder, strings=strings) -> str:
            return f"{folder.name}[{j}] (sample_id {strings['sample_id'][j]!r})"

        try:  # batched over the shard (the image and masks are not read: no rule needs them)
            check_columns({**arrays, **{s: strings[s] for s in STRINGS}}, where=where)
        except SampleError as e:
            raise DatasetError(str(e)) from e
        for j, sid in enumerate(strings["sample_id"]):
            if sid in seen:
                raise DatasetError(f"{where(j)}: duplicate sample_id")
            seen.add(sid)
        total += count
    return total
