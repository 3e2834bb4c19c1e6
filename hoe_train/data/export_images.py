"""hoe-export-images: a canonical dataset's images as PNGs, with their K and hand boxes.

    hoe-export-images DATASET --out DIR [--limit N]

Writes ``DIR/<index>_<sample_id>.png`` (the 256 x 256 crops, RGB) and ``DIR/images.json``
(``format`` :data:`FORMAT`): ``images`` maps each PNG's file name to its ``index`` and
``sample_id`` in the dataset, ``K`` (3, 3) [px] (the crop's intrinsics, OpenCV pixel centres),
``bbox`` [x0, y0, x1, y1] [px] or null and ``bbox_from``. The box is the one ``hoe-infer``
crops around: where the sample has a hand mask, the extent of the hand and object masks
(pixel columns i0..i1 give x0 = i0 - 0.5, x1 = i1 + 0.5), the region the dataset's crop was
made around (the synthetic and converted crops are 1.3 x the projected hand-and-object box);
else, where it has 2D joints, their extent clipped to the image (tighter: joints lie inside
the hand's outline); else null (no hand: hoe-infer centre-crops). So

    hoe-infer DIR --bboxes DIR/images.json --bundle BUNDLE --out PRED

runs the network on the exported images with their boxes and intrinsics. ``DIR`` must be new
(or empty); the files are written to a hidden folder beside it that is renamed to ``DIR`` once
complete, so an interrupted export leaves no ``DIR``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from pathlib import Path

__all__ = ["FORMAT", "INDEX_NAME", "sample_box", "export_images", "build_parser", "main"]

FORMAT = "hoe_train.export_images/1"
INDEX_NAME = "images.json"


def sample_box(sample: dict) -> tuple[list[float] | None, str | None]:
    """(bbox [x0, y0, x1, y1] [px] or None, where it came from) of one canonical sample: the
    rule of the module docstring."""
    import numpy as np

    from .schema import FLAGS, IMAGE_SIZE

    has = dict(zip(FLAGS, np.asarray(sample["has"], bool).tolist(), strict=True))
    if has["hand_mask"] and sample["hand_mask"].any():
        mask, source = sample["hand_mask"], "hand_mask"
        if has["object_mask"] and sample["object_mask"].any():
            mask, source = mask | sample["object_mask"], "hand_mask+object_mask"
        cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
        return [float(cols[0]) - 0.5, float(rows[0]) - 0.5, float(cols[-1]) + 0.5,
                float(rows[-1]) + 0.5], source
    if has["hand_2d"]:
        uv = np.asarray(sample["joints_2d"], np.float64)
        lo = np.clip(uv.min(0), -0.5, IMAGE_SIZE - 0.5)
        hi = np.clip(uv.max(0), -0.5, IMAGE_SIZE - 0.5)
        if (hi > lo).all():
            return [float(v) for v in (*lo, *hi)], "joints_2d"
    return None, None


def _file_name(index: int, sample_id: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", sample_id).strip("._")[:80]
    return f"{index:06d}_{safe}.png" if safe else f"{index:06d}.png"


def export_images(dataset, out, *, limit: int | None = None, progress: bool = True) -> dict:
    """Write the first ``limit`` (None: all) samples of the canonical dataset folder
    ``dataset`` to the new folder ``out`` (layout: module docstring); returns the index
    written. Raises :class:`~hoe_train.data.shards.DatasetError` for an unreadable dataset,
    ValueError for a bad ``limit`` or an ``out`` that holds files."""
    import numpy as np
    from PIL import Image
    from rich.progress import BarColumn, MofNCompleteColumn, Progress

    from .shards import CanonicalDataset

    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1, got {limit}")
    out = Path(out)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise ValueError(f"{out}: exists and is not an empty folder; give a new one")
    ds = CanonicalDataset(dataset)
    n = len(ds) if limit is None else min(limit, len(ds))
    images = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), disable=not progress) as bar:
            task = bar.add_task("hoe-export-images", total=n)
            for i in range(n):
                sample = ds[i]
                name = _file_name(i, sample["sample_id"])
                Image.fromarray(sample["image"]).save(tmp / name, format="PNG")
                box, box_from = sample_box(sample)
                images[name] = {"index": i, "sample_id": sample["sample_id"],
                                "K": np.asarray(sample["K"], np.float64).tolist(),
                                "bbox": None if box is None else [float(v) for v in box],
                                "bbox_from": box_from}
                bar.advance(task)
        index = {"format": FORMAT, "dataset": str(Path(dataset).resolve()), "count": n,
                 "units": "pixels of the exported image (OpenCV pixel centres: pixel u spans "
                          "u - 0.5 .. u + 0.5); K maps camera-frame metres to them",
                 "images": images}
        (tmp / INDEX_NAME).write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
        if out.exists():
            out.rmdir()  # empty, checked above
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return index


def build_parser() -> argparse.ArgumentParser:
    from ..cli_args import HelpFormatter

    ap = argparse.ArgumentParser(
        prog="hoe-export-images", description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
        epilog=f"Writes DIR/<index>_<sample_id>.png and DIR/{INDEX_NAME}, which maps each PNG "
               "to its K [px] and hand box [x0, y0, x1, y1] [px] (the extent of the hand and "
               "object masks, else of the 2D joints, else null): pass it to hoe-infer as "
               f"--bboxes DIR/{INDEX_NAME}.")
    ap.add_argument("dataset", help="a canonical-format dataset folder (hoe-synth or "
                                    "hoe-convert output)")
    ap.add_argument("--out", required=True, help="output folder (new or empty)")
    ap.add_argument("--limit", type=int, default=None,
                    help="export the first N samples only (None: all)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .shards import DatasetError

    try:
        index = export_images(args.dataset, args.out, limit=args.limit,
                              progress=not args.no_progress)
    except (DatasetError, ValueError) as exc:
        print(f"hoe-export-images: {exc}", file=sys.stderr)
        return 2
    boxed = sum(e["bbox"] is not None for e in index["images"].values())
    print(f"hoe-export-images: wrote {index['count']} images ({boxed} with a hand box) and "
          f"{Path(args.out) / INDEX_NAME}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
