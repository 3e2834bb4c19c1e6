"""``hoe-convert``'s driver: a parser's frames -> a canonical dataset folder, in parallel,
resumable chunks. Turning frames into samples is :mod:`.sample` (MANO, ellipsoids, crop).

Frames are split into chunks of ``shard_frames`` consecutive ids. A worker process (or this
one, ``workers=1``) loads a chunk's frames from the parser, makes their samples
(:func:`~.sample.make_samples`) and stages the chunk's shard; this process publishes it
(``shard-<chunk>``, renamed into place) and records it in the index: ``index.json``'s
``convert`` key holds the run's identity, the finished chunks with their skip counts, and
``listing_skipped``, what the parser left out while listing frames ({what: reason}, a parser's
``skipped``: ContactPose's cameras without extracted images, GRAB's sequences without contact);
the skipped frames with their messages go to ``convert/chunk-<k>.json``; each chunk's record
also counts its converted frames that lack an optional label (``without``: a mask the dataset
gives for some frames only, :data:`OPTIONAL_LABELS`), which the summary reports. The label
residual (each hand link's ellipsoid from the fitted beta*, theta* against the box fitted to its
mesh segment, :func:`~hoe_train.mano.to_ellipsoids.mano_to_state`) goes to
``convert/residual-<k>.json`` per chunk: ``{"unit": "mm", "links": [16 names], "sample_ids":
[...], "centre_error": [[16 per hand]], "axis_error": [[16 per hand]]}`` in the shard's order
(centre distance; the largest half-axis difference), 0.1 um steps; the chunk's record keeps
its hand count, mean and max centre error (``residual``), and the summary the distribution.
Resuming keeps the finished chunks, removes anything unlisted and redoes the rest; it is
refused when the identity (dataset, root, parser options, frame list, MANO models, options,
how the labels are fitted) differs.

The progress bar counts frames: each frame advances it once it is converted or skipped
(workers report through a queue), and a chunk's commit makes up any it did not report.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import shutil
import time
from collections import defaultdict
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from ...atomic import write_text
from ...process_guard import die_with_parent
from ..schema import FLAGS
from ..shards import INDEX, new_index, read_index, write_index, write_shard
from .frame import Frame, FrameError
from .registry import DatasetParser
from .sample import RESIDUAL_KEYS, SampleMaker, make_samples

__all__ = ["OPTIONAL_LABELS", "ConvertError", "ConvertSummary", "convert"]

_FORMAT = 1  # of the index's "convert" record
_EXAMPLES = 3  # examples per reason in the summary
_RESIDUAL_DECIMALS = 4  # [mm] in the residual side files: 0.1 um
# How (beta*, theta*) are fitted, part of a run's identity: a resume never mixes two kinds.
_LABEL_FIT = "closed form, then least squares on the six poles (hoe_train.hand.inverse)"
# Labels a dataset may give for some frames only (HO3D's masks, FreiHAND's evaluation split):
# the summary counts the converted frames without each, so that none goes missing unnoticed.
OPTIONAL_LABELS: tuple[str, ...] = ("hand_mask", "object_mask")


class ConvertError(RuntimeError):
    """The conversion cannot go on (bad output folder, refused resume, a frame with
    ``on_error="stop"``); the message says what and where."""


class _Stop(BaseException):  # not an Exception: no per-frame handler may swallow it
    pass


@dataclasses.dataclass
class ConvertSummary:
    """converted / skipped frames of the whole output (resumed chunks included); skipped maps a
    reason to its count, examples a reason to its first (frame id, message) pairs;
    listing_skipped what the parser left out while listing frames ({what: reason}); without
    maps an optional label (:data:`OPTIONAL_LABELS`) to the number of converted frames that lack
    it, without_examples to the first of their ids. residual: the label residual's distribution
    over the converted hands [mm] (empty without one): ``hands``; ``centre_mean``,
    ``centre_max``, ``axis_max`` (each {mean, median, p95, max} over the hands of a hand's mean
    centre error over its 16 links, its largest, its largest half-axis error); ``worst``
    (sample id, link, centre error); ``missing``, side files that could not be read."""

    out: str
    converted: int
    skipped: dict[str, int]
    examples: dict[str, list[tuple[str, str]]]
    seconds: float
    chunks: int
    resumed_chunks: int
    listing_skipped: dict[str, str] = dataclasses.field(default_factory=dict)
    without: dict[str, int] = dataclasses.field(default_factory=dict)
    without_examples: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    residual: dict = dataclasses.field(default_factory=dict)

    @property
    def n_skipped(self) -> int:
        return sum(self.skipped.values())

    def __str__(self) -> str:
        listed = (f", {len(self.listing_skipped)} left out while listing"
                  if self.listing_skipped else "")
        lines = [f"hoe-convert: {self.converted} frames converted, {self.n_skipped} skipped"
                 f"{listed}, in {self.out} ({self.chunks} chunks, {self.resumed_chunks} kept "
                 f"from before) in {self.seconds:.1f} s"]
        for label, n in self.without.items():
            ex = self.without_examples.get(label, [])
            more = ", ..." if n > len(ex) else ""
            lines.append(f"  {n} of the {self.converted} converted frames have no {label} (the "
                         f"dataset gives none for them): {', '.join(ex)}{more}")
        lines += self._residual_lines()
        if self.skipped:
            width = max(len("reason"), *map(len, self.skipped))
            lines.append(f"  {'reason':<{width}}  {'frames':>7}  first")
            for reason, n in sorted(self.skipped.items(), key=lambda kv: -kv[1]):
                ex = self.examples.get(reason, [])
                lines.append(f"  {reason:<{width}}  {n:>7}  {', '.join(i for i, _ in ex)}")
                if ex:
                    lines.append(f"  {'':<{width}}           e.g. {ex[0][1]}")
        if self.listing_skipped:
            groups: dict[str, list[str]] = defaultdict(list)
            for what, why in self.listing_skipped.items():
                groups[why].append(what)
            lines.append(f"  left out while listing frames  {len(self.listing_skipped):>7}  "
                         "first (the reason below)")
            for why, whats in sorted(groups.items(), key=lambda kv: -len(kv[1])):
                more = f", ... (+{len(whats) - _EXAMPLES})" if len(whats) > _EXAMPLES else ""
                lines.append(f"  {'':<29}  {len(whats):>7}  {', '.join(whats[:_EXAMPLES])}"
                             f"{more}")
                lines.append(f"  {'':<29}           {why}")
        return "\n".join(lines)

    def _residual_lines(self) -> list[str]:
        r = self.residual
        if not r.get("hands"):
            return [f"  label residual: unreadable ({', '.join(r['missing'])})"] if r else []
        lines = [f"  label residual of {r['hands']} hands [mm] (the ellipsoids of the fitted "
                 "beta*, theta* vs the boxes of the mesh segments):",
                 f"  {'':<28}{'mean':>8}{'median':>8}{'p95':>8}{'max':>8}"]
        for key, what in (("centre_mean", "centre error, link mean"),
                          ("centre_max", "centre error, worst link"),
                          ("axis_max", "half-axis error, worst link")):
            lines.append(f"  {what:<28}" + "".join(f"{r[key][q]:>8.2f}" for q in
                                                     ("mean", "median", "p95", "max")))
        sid, link, mm = r["worst"]
        lines.append(f"  worst: {link} of {sid!r} ({mm:.2f} mm); every hand and link in "
                     f"{Path(self.out) / 'convert'}/residual-*.json")
        if r.get("missing"):
            lines.append(f"  (unreadable, left out: {', '.join(r['missing'])})")
        return lines


@dataclasses.dataclass
class _Job:
    """What a worker needs (picklable): the parser, the sample maker, what to do on errors."""

    parser: DatasetParser
    maker: SampleMaker
    on_error: str


def _reason(e: Exception) -> str:
    key = getattr(e, "key", None)
    return type(e).__name__ + (f" ({key})" if key else "")


def _message(frame_id: str, e: Exception) -> str:
    msg = str(e)
    return msg if isinstance(e, FrameError) or frame_id in msg else f"frame {frame_id!r}: {msg}"


def _convert_frames(job: _Job, ids: list[str], tick=None, residuals: dict | None = None
                    ) -> tuple[list[dict], list[list[str]]]:
    """Samples of the frames ``ids`` (in order) and the skipped ones [id, reason, message];
    ``tick()`` once per frame converted or skipped; ``residuals`` filled as by
    :func:`~.sample.make_samples`."""
    skipped: list[list[str]] = []

    def fail(fid: str, e: Exception, reason: str | None = None) -> None:
        msg = _message(fid, e)
        if job.on_error == "stop":
            raise _Stop(msg)
        skipped.append([fid, reason or _reason(e), msg])
        if tick is not None:
            tick()

    frames = []
    for fid in ids:
        try:
            f = job.parser.load(fid)
            if not isinstance(f, Frame):
                raise TypeError(f"{type(job.parser).__name__}.load returned "
                                f"{type(f).__name__}, not a Frame")
            if f.frame_id != fid:
                raise ValueError(f"{type(job.parser).__name__}.load({fid!r}) returned the "
                                 f"frame {f.frame_id!r}")
            frames.append(f.validated())
        except Exception as e:  # noqa: BLE001 - reported per frame
            fail(fid, e)
    samples = make_samples(job.maker, frames, fail,
                           None if tick is None else lambda _fid: tick(), residuals)
    return samples, skipped


def _chunk(job: _Job, k: int, ids: list[str], tick=None) -> dict:
    """Convert chunk ``k``; its shard is staged (published by the main process)."""
    residuals: dict = {}
    try:
        samples, skipped = _convert_frames(job, ids, tick, residuals)
    except _Stop as e:
        return {"chunk": k, "error": str(e)}
    tmp = write_shard(job.maker.out, _shard_name(k), samples, staged=True) if samples else None
    return {"chunk": k, "tmp": None if tmp is None else str(tmp), "count": len(samples),
            "frames": len(ids), "skipped": skipped, "without": _without(samples),
            "residual": _residual_table(samples, residuals)}


def _residual_table(samples: list[dict], residuals: dict) -> dict | None:
    """A chunk's label residuals as its side file holds them (module docstring), in the
    shard's sample order; None without a hand."""
    from hoe_train.hand.topology import LINK_NAMES

    ids = [s["sample_id"] for s in samples if s["sample_id"] in residuals]
    if not ids:
        return None
    table = {"unit": "mm", "links": list(LINK_NAMES), "sample_ids": ids}
    for key in RESIDUAL_KEYS:
        mm = np.stack([residuals[i][key] for i in ids]).astype(np.float64) * 1e3
        table[key] = np.round(mm, _RESIDUAL_DECIMALS).tolist()
    return table


def _residual_path(out: Path, k: int) -> Path:
    return out / "convert" / f"residual-{k:05d}.json"


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(x.mean()), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _without(samples: list[dict]) -> dict[str, list]:
    """{label: [count, first ids]} of the samples that lack each optional label."""
    out = {}
    for label in OPTIONAL_LABELS:
        i = FLAGS.index(label)
        ids = [s["sample_id"] for s in samples if not s["has"][i]]
        if ids:
            out[label] = [len(ids), ids[:_EXAMPLES]]
    return out


_WORKER: tuple | None = None  # (job, the progress queue or None), per worker process


def _init_worker(job: _Job, ticks) -> None:
    die_with_parent()  # a parent killed with SIGKILL takes its workers with it
    import torch

    global _WORKER
    torch.set_num_threads(1)  # the workers fill the cores already
    _WORKER = (job, ticks)


def _worker(task) -> dict:
    job, ticks = _WORKER
    k = task[0]
    try:
        return _chunk(job, *task, tick=None if ticks is None else lambda: ticks.put(k))
    except KeyboardInterrupt:  # Ctrl-C reaches the workers too: report it as a result
        return {"chunk": k, "interrupted": True}


# ---------------------------------------------------------------------------------------------
# The output folder


def _shard_name(k: int) -> str:
    return f"shard-{k:05d}"


def _model_id(model) -> dict:
    """The file's md5 and a hash of the loaded arrays (which ``fix_left_shapedirs`` changes)."""
    h = hashlib.sha1()
    for a in (model.v_template, model.weights, model.shapedirs, model.hands_components):
        h.update(np.ascontiguousarray(a).tobytes())
    return {"md5": model.md5, "sha1": h.hexdigest()}


def _plain(v):
    """A parser attribute as JSON data (paths as strings, small arrays as lists, large ones by
    hash, sets sorted), or None when it is not plain data (left out of the identity)."""
    def default(x):
        if isinstance(x, np.ndarray) and x.size > 64:
            return f"array {x.shape} sha1:{hashlib.sha1(x.tobytes()).hexdigest()}"
        if isinstance(x, np.ndarray | np.generic):
            return x.tolist()
        if isinstance(x, set | frozenset):
            return sorted(x, key=repr)
        if isinstance(x, Path):
            return str(x)
        raise TypeError(type(x).__name__)

    try:
        return {"value": json.loads(json.dumps(v, default=default))}
    except (TypeError, ValueError):
        return None


def _identity(parser: DatasetParser, mano: dict, ids: list[str], **options) -> dict:
    """What must match for a resume: dataset, root, split, the parser's public attributes (its
    options; not ``skipped``), the frame list, the MANO models and the pipeline options."""
    params = {k: p["value"] for k, v in sorted(vars(parser).items())
              if not k.startswith("_") and k != "skipped" and (p := _plain(v)) is not None}
    params["root"] = str(Path(parser.root).resolve())
    return {"format": _FORMAT, "dataset": parser.name,
            "parser": f"{type(parser).__module__}.{type(parser).__qualname__}",
            "parser_options": params, "frames": len(ids),
            "frame_ids_sha1": hashlib.sha1("\n".join(ids).encode()).hexdigest(),
            "mano": {s: _model_id(m) for s, m in sorted(mano.items())}, **options}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _listing_skipped(parser: DatasetParser) -> dict[str, str]:
    """The parser's ``skipped`` ({what: reason}, filled by frame_ids), as strings."""
    skipped = getattr(parser, "skipped", None) or {}
    if not isinstance(skipped, dict):
        raise ConvertError(f"{parser.name}: the parser's 'skipped' must be a dict {{what: "
                           f"reason}}, got {type(skipped).__name__}")
    return {str(k): str(v) for k, v in skipped.items()}


def _no_frames(parser: DatasetParser) -> str:
    """What a root without frames lacks, with what the parser left out while listing."""
    listing = _listing_skipped(parser)
    msg = f"no frames listed under {parser.root} (split {parser.split!r})"
    if listing:
        shown = "; ".join(f"{what}: {why}" for what, why in list(listing.items())[:_EXAMPLES])
        more = f"; ... (+{len(listing) - _EXAMPLES})" if len(listing) > _EXAMPLES else ""
        msg += f", {len(listing)} left out while listing ({shown}{more})"
    return msg


def _prepare(out: Path, identity: dict, resume: bool, source: str, listing: dict) -> dict:
    """The index to convert into (a new one, or the resumed one); ``listing``: the parser's
    listing-time skips, recorded in the ``convert`` record."""
    if (out / INDEX).exists():
        if not resume:
            raise ConvertError(f"{out}: already holds a dataset; pass --resume (resume=True) "
                               "to finish it, or choose a new folder")
        index = read_index(out)
        conv = index.get("convert")
        if not isinstance(conv, dict) or not isinstance(conv.get("chunks"), dict):
            raise ConvertError(f"{out / INDEX}: not written by hoe-convert (no 'convert' "
                               "record); cannot resume into it")
        old, new = _flat(conv.get("identity", {})), _flat(json.loads(json.dumps(identity)))
        diff = [f"{k}: {old.get(k)!r} there, {new.get(k)!r} now" for k in sorted(set(old)
                | set(new)) if json.dumps(old.get(k)) != json.dumps(new.get(k))]  # NaN == NaN
        if diff:
            raise ConvertError(f"refusing to resume into {out}: it was converted from another "
                               f"dataset or with other options ({'; '.join(diff)})")
        listed = {c["shard"] for c in conv["chunks"].values() if c.get("shard")}
        for name in sorted(listed):
            if not (out / name).is_dir():
                raise ConvertError(f"{out / name}: listed in {out / INDEX} but missing; "
                                   "convert into a new folder")
        for p in out.iterdir():  # debris of an interrupted run
            if (p.name.startswith("shard-") and p.name not in listed) or (
                    p.name.startswith(".shard-") and p.name.endswith(".tmp")):
                shutil.rmtree(p, ignore_errors=True)
        conv["listing_skipped"] = listing
        write_index(out, index)
        return index
    if out.exists() and any(not p.name.startswith(".") for p in out.iterdir()):
        raise ConvertError(f"{out}: is not empty and holds no dataset index; choose an empty or "
                           "new folder")
    out.mkdir(parents=True, exist_ok=True)
    index = new_index(source)
    index["convert"] = {"identity": identity, "chunks": {}, "listing_skipped": listing}
    write_index(out, index)
    return index


def _commit(out: Path, index: dict, res: dict) -> None:
    """Publish a chunk's shard, write its skipped frames, then list it in the index."""
    k, name = res["chunk"], None
    if res["tmp"] is not None:
        name = _shard_name(k)
        os.replace(res["tmp"], out / name)
    counts: dict[str, int] = defaultdict(int)
    for _, reason, _ in res["skipped"]:
        counts[reason] += 1
    if res["skipped"]:
        write_text(out / "convert" / f"chunk-{k:05d}.json", json.dumps(res["skipped"], indent=0))
    table, record = res["residual"], None
    if table is not None:
        write_text(_residual_path(out, k), json.dumps(table))
        centre = np.array(table["centre_error"])
        record = {"hands": len(centre), "centre_error_mean_mm": round(float(centre.mean()), 4),
                  "centre_error_max_mm": round(float(centre.max()), 4)}
    else:
        _residual_path(out, k).unlink(missing_ok=True)  # of an interrupted run's try
    chunks = index["convert"]["chunks"]
    chunks[str(k)] = {"shard": name, "count": res["count"], "frames": res["frames"],
                      "skipped": dict(counts), "without": res["without"], "residual": record}
    index["shards"] = [{"name": c["shard"], "count": c["count"]}
                       for _, c in sorted(chunks.items(), key=lambda kv: int(kv[0]))
                       if c["shard"]]
    write_index(out, index)


def _summary(out: Path, index: dict, seconds: float, resumed: int, n_chunks: int,
             n_examples: int = _EXAMPLES) -> ConvertSummary:
    chunks = index["convert"]["chunks"]
    skipped: dict[str, int] = defaultdict(int)
    examples: dict[str, list[tuple[str, str]]] = defaultdict(list)
    without: dict[str, int] = defaultdict(int)
    without_examples: dict[str, list[str]] = defaultdict(list)
    for k, c in sorted(chunks.items(), key=lambda kv: int(kv[0])):
        for label, (n, ids) in c.get("without", {}).items():
            without[label] += n
            without_examples[label] += ids[:n_examples - len(without_examples[label])]
        for reason, n in c["skipped"].items():
            skipped[reason] += n
        path = out / "convert" / f"chunk-{int(k):05d}.json"
        if any(len(examples[r]) < n_examples for r in c["skipped"]) and path.is_file():
            for fid, reason, msg in json.loads(path.read_text()):
                if len(examples[reason]) < n_examples:
                    examples[reason].append((fid, msg))
    return ConvertSummary(str(out), sum(c["count"] for c in chunks.values()), dict(skipped),
                          dict(examples), seconds, n_chunks, resumed,
                          dict(index["convert"].get("listing_skipped", {})),
                          {k: without[k] for k in OPTIONAL_LABELS if k in without},
                          {k: without_examples[k] for k in OPTIONAL_LABELS if k in without},
                          _residual_summary(out, chunks))


def _residual_summary(out: Path, chunks: dict) -> dict:
    """:attr:`ConvertSummary.residual` from the side files of the chunks with hands."""
    ids, centre, axis, missing = [], [], [], []
    for k, c in sorted(chunks.items(), key=lambda kv: int(kv[0])):
        if not (c.get("residual") or {}).get("hands"):
            continue
        path = _residual_path(out, int(k))
        try:
            table = json.loads(path.read_text())
            rows = [np.asarray(table[key], dtype=np.float64).reshape(-1, 16)
                    for key in RESIDUAL_KEYS]
            if not len(rows[0]) == len(rows[1]) == len(table["sample_ids"]):
                raise ValueError("rows and sample_ids differ in length")
        except (OSError, ValueError, KeyError, TypeError) as e:
            missing.append(f"{path.name} ({e})")
            continue
        ids += table["sample_ids"]
        centre.append(rows[0])
        axis.append(rows[1])
    if not ids:
        return {"missing": missing} if missing else {}
    from hoe_train.hand.topology import LINK_NAMES

    centre, axis = np.concatenate(centre), np.concatenate(axis)
    worst = np.unravel_index(int(centre.argmax()), centre.shape)
    return {"hands": len(ids), "centre_mean": _stats(centre.mean(1)),
            "centre_max": _stats(centre.max(1)), "axis_max": _stats(axis.max(1)),
            "worst": (ids[worst[0]], LINK_NAMES[worst[1]], float(centre[worst])),
            "missing": missing}


def convert(parser: DatasetParser, mano: dict, out, *, workers: int = 2,
            shard_frames: int = 256, resume: bool = False, max_distance_mm: float | None = None,
            on_error: str = "skip", progress: bool = True, limit: int | None = None,
            margin: float = 1.3) -> ConvertSummary:
    """Convert ``parser``'s frames into a canonical dataset folder ``out`` (module docstring).

    mano: {"right": ManoModel, "left": ManoModel}, only the sides the frames need (a frame
    whose side is missing is skipped, naming the file to pass). workers: processes (1: in this
    process). shard_frames: frames per chunk (= per shard). resume: finish an interrupted
    conversion into ``out`` (refused when its dataset or options differ). max_distance_mm: skip
    frames whose hand is farther than this from the object's surface (paper: 5 mm).
    on_error: "skip" (report the frame by id) or "stop" (raise ConvertError). progress: a
    per-frame progress bar on stderr. limit: the first N frames only. margin: the crop's side
    over the hand-object box's longer side.
    Raises ConvertError, ValueError for bad options, DatasetRootError (writing nothing) when the
    parser lists no frame; KeyboardInterrupt passes through, leaving the finished chunks listed.
    """
    if on_error not in ("skip", "stop"):
        raise ValueError(f"on_error must be 'skip' or 'stop', got {on_error!r}")
    for name, v in (("workers", workers), ("shard_frames", shard_frames)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if limit is not None and (not isinstance(limit, int) or limit < 1):
        raise ValueError(f"limit must be an integer >= 1 or None, got {limit!r}")
    if max_distance_mm is not None and not (math.isfinite(max_distance_mm)
                                            and max_distance_mm > 0):
        raise ValueError(f"max_distance_mm must be a positive number of mm, got "
                         f"{max_distance_mm!r}")
    if not (math.isfinite(margin) and margin >= 1.0):
        raise ValueError(f"margin must be >= 1, got {margin!r}")
    if not mano or any(s not in ("right", "left") or m.side != s for s, m in mano.items()):
        raise ValueError(f"mano must map 'right' / 'left' to models of that side, got "
                         f"{ {s: getattr(m, 'side', None) for s, m in mano.items()} }")
    start = time.perf_counter()
    ids = list(parser.frame_ids())
    if not ids:  # a root that passed check_root but holds nothing to convert: say what is not
        raise parser.root_error(_no_frames(parser))
    if limit is not None:
        ids = ids[:limit]
    if len(set(ids)) != len(ids):
        raise ConvertError(f"{parser.name}: frame_ids() repeats ids; they must be unique")
    out = Path(out)
    identity = _identity(parser, mano, ids, shard_frames=shard_frames,
                         max_distance_mm=max_distance_mm, margin=margin, limit=limit,
                         label_fit=_LABEL_FIT)
    index = _prepare(out, identity, resume, parser.name, _listing_skipped(parser))
    n_chunks = -(-len(ids) // shard_frames)
    done = index["convert"]["chunks"]
    todo = [(k, ids[k * shard_frames:(k + 1) * shard_frames]) for k in range(n_chunks)
            if str(k) not in done]
    job = _Job(parser, SampleMaker(mano, str(out), parser.name, max_distance_mm, margin),
               on_error)
    try:
        _run(job, todo, out, index, workers, progress)
    finally:
        for p in out.glob(".shard-*.tmp"):  # staged shards of unfinished chunks
            shutil.rmtree(p, ignore_errors=True)
    return _summary(out, index, time.perf_counter() - start, n_chunks - len(todo), n_chunks)


def _run(job: _Job, todo: list, out: Path, index: dict, workers: int, progress: bool) -> None:
    """Convert the chunks ``todo`` [(k, ids)] in this process or in worker processes,
    committing each as it comes; the bar advances per frame (a worker writes a chunk's number
    per frame to a SimpleQueue before it returns the chunk, so they are drained before its
    commit). A worker that dies ends the run with ConvertError (no hang)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    pool = ticks = None
    reported: dict[int, int] = defaultdict(int)  # frames ticked per uncommitted chunk
    pending = {k for k, _ in todo}
    with Progress("[progress.description]{task.description}", BarColumn(),
                  MofNCompleteColumn(), TimeRemainingColumn(), console=Console(stderr=True),
                  disable=not progress) as bar:
        task = bar.add_task(f"hoe-convert {job.parser.name}", total=sum(len(c) for _, c in todo))

        def tick(k: int) -> None:
            if k in pending:
                reported[k] += 1
                bar.advance(task, 1)

        def drain() -> None:
            while ticks is not None and not ticks.empty():
                tick(ticks.get())

        def finish(res: dict) -> None:
            if res.get("interrupted"):
                raise KeyboardInterrupt
            if "error" in res:
                raise ConvertError(f"{res['error']} (stopped: on_error='stop'; finished "
                                   "chunks are kept, resume to go on)")
            _commit(out, index, res)
            k = res["chunk"]
            pending.discard(k)
            bar.advance(task, max(res["frames"] - reported.pop(k, 0), 0))

        try:
            if workers > 1 and len(todo) > 1:
                ctx = mp.get_context("spawn")
                ticks = ctx.SimpleQueue() if progress else None
                pool = ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx,
                                           initializer=_init_worker, initargs=(job, ticks))
                try:
                    waiting = {pool.submit(_worker, task) for task in todo}
                    while waiting:
                        finished, waiting = wait(waiting, timeout=0.1,
                                                 return_when=FIRST_COMPLETED)
                        drain()
                        for future in finished:
                            finish(future.result())
                except BrokenProcessPool:
                    raise ConvertError("a worker process died (killed, or out of memory: try "
                                       "fewer --workers); finished chunks are kept, resume "
                                       "to go on") from None
            else:
                for k, chunk_ids in todo:
                    finish(_chunk(job, k, chunk_ids, (lambda k=k: tick(k)) if progress
                                  else None))
        except BaseException:
            if pool is not None:  # stop the chunks still running
                for proc in list((getattr(pool, "_processes", None) or {}).values()):
                    proc.terminate()
            raise
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            if ticks is not None:
                ticks.close()
