"""hoe-infer: images or folders of images -> per image a JSON, an overlay PNG and a GLB.

    hoe-infer IMAGES_OR_FOLDERS... --bundle BUNDLE --out DIR [--bbox X0,Y0,X1,Y1 |
              --bboxes BOXES.json] [--refine] [--batch 16] [--device cpu|cuda]
              [--intrinsics FX FY CX CY] [--no-glb]
              [--refine-iterations 30 --refine-samples 300 --refine-steps 120]
              [--refine-cost held|paper] [--refine-backend auto|mujoco|warp]
              [--refine-device cuda] [--threads T]

The network sees a 256 x 256 square crop. With a hand box (``--bbox`` for every image, or
``--bboxes``: a JSON of one box per image, the layout in ``boxes.py``; ``hoe-export-images``
writes one) the crop is the square of 1.3 x the box's longer side centred on it, the rule the
training data are cropped by (``SynthConfig.margin``), padded with black where it leaves the
image. Without one the image is centre-cropped, with a warning naming it: the estimate is good
only where the hand and its object fill that square much as they fill a training crop.

Folders are listed (not recursively, hidden files left out, sorted by name). Files that are not
readable images, images under 32 px on the short side (the network's square crop is resized
to 256 x 256: below 32 px an 8x upsampling leaves nothing to see), boxes that are bad or outside
their image and images without an entry in ``--bboxes`` are reported by name and skipped; a crop
under 256 px is processed with a warning (upsampled). With --refine
(``refine.service.refine_states``, as hoe-refine and eval.py), a state that cannot be
simulated (outside the physical bounds) is written unrefined, with a warning and its reason in
the JSON. Outputs are ``DIR/<stem>.json``, ``DIR/<stem>.png`` (the overlay, drawn on the whole
input image) and ``DIR/<stem>.glb`` (stems made unique with ``-1``, ``-2`` ...); keys and units
of the JSON are in ``outputs.py``. Exit code 0 when at least one image was processed, 1 when
none was, 2 for a bad bundle, box file or arguments. """

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "list_inputs"]


def build_parser() -> argparse.ArgumentParser:
    from ..cli_args import HelpFormatter
    from ..physics.backend import AUTO, backend_names
    from ..refine.config import COST_FORMS, RefineConfig
    from .image_size import IMAGE_SIZE, MIN_IMAGE_SIDE

    ap = argparse.ArgumentParser(
        prog="hoe-infer", description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
        epilog="The crop: with a hand box, the square of 1.3 x the box's longer side centred "
               "on it (the synthetic data's crop rule, SynthConfig.margin), black where it "
               "leaves the image; without one, the central square of the image (a warning "
               "names each such image). The overlay PNG is the whole input image: predicted "
               "hand mask tinted red, object mask blue, the projected ellipsoid state outlined "
               "yellow, 2D joints and bones white, object centre cyan, the network's crop "
               "outlined magenta.")

    ap.add_argument("inputs", nargs="+",
                    help="image files or folders of images: at least "
                         f"{MIN_IMAGE_SIDE} px on the short side (smaller ones are skipped), "
                         f"warned about where the crop is below {IMAGE_SIZE} px (upsampled to "
                         f"the network's {IMAGE_SIZE} x {IMAGE_SIZE} input)")
    ap.add_argument("--bundle", required=True, help="a folder written by hoe-export")
    ap.add_argument("--out", required=True, help="output folder")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--bbox", type=_bbox_arg, default=None, metavar="X0,Y0,X1,Y1",
                       help="the box around the hand (and the object it holds) in pixels of "
                            "the input image, for every input image; the crop is the square "
                            "of 1.3 x its longer side centred on it (none: centre crop)")
    where.add_argument("--bboxes", default=None, metavar="BOXES.json",
                       help="a JSON object mapping each image (its path as given, absolute "
                            "path or file name) to [x0, y0, x1, y1] in its pixels, to null "
                            "(centre crop), or to {\"bbox\": [...], \"K\": 3 x 3}; the "
                            "images.json of hoe-export-images is one")
    ap.add_argument("--refine", action="store_true", help="refine with the physics sampler")
    ap.add_argument("--batch", type=int, default=16, help="images per network batch")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                    default=None, help="pinhole intrinsics of every input image [px] (over "
                    "the K of --bboxes entries): gives the palm's camera-frame translation")
    ap.add_argument("--no-glb", action="store_true", help="skip the GLB scenes")
    d = RefineConfig()
    ap.add_argument("--refine-iterations", type=int, default=d.iterations,
                    help="sampler iterations K")
    ap.add_argument("--refine-samples", type=int, default=d.samples,
                    help="samples per iteration N")
    ap.add_argument("--refine-steps", type=int, default=d.steps,
                    help="simulated steps per sample T")
    ap.add_argument("--refine-cost", choices=COST_FORMS, default=d.cost,
                    help="the sampler cost's form: held (a held grasp near the estimate) or "
                         "paper (Eq. 6 as published)")
    ap.add_argument("--refine-backend", choices=(*backend_names(), AUTO), default=d.backend,
                    help="physics backend of --refine (auto: mujoco-warp on CUDA where a GPU "
                         "is visible, else MuJoCo C)")
    ap.add_argument("--refine-device", default=d.device,
                    help="Warp device of --refine-backend warp (cpu, cuda, cuda:N)")
    ap.add_argument("--threads", type=int, default=d.threads,
                    help="MuJoCo C threads of --refine (None: all cores)")
    return ap


def list_inputs(inputs) -> tuple[list[Path], list[str]]:
    """(files, problems): folders expanded to their sorted non-hidden files; a missing path
    becomes one problem line naming it."""
    files, problems = [], []
    for name in inputs:
        p = Path(name)
        if p.is_dir():
            files += sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
        elif p.is_file():
            files.append(p)
        else:
            problems.append(f"{name}: no such file or folder")
    return files, problems


def _bbox_arg(text: str):
    from .boxes import BoxError, parse_bbox

    try:
        return parse_bbox(text)
    except BoxError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _read(path: Path):
    """(H, W, 3) uint8 RGB, or raise ValueError naming the file (not a readable image, or too
    small: :func:`~hoe_train.inference.image_size.check_image_size`)."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    from .image_size import check_image_size

    try:
        with Image.open(path) as im:
            image = np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from exc
    check_image_size(*image.shape[:2], str(path))
    return image


def _crop_of(path: Path, image, args, boxes, margin) -> tuple:
    """(box or None, K or None, warnings) of one image: its --bbox / --bboxes entry checked
    against it (ValueError naming it: no entry, box outside it or too small)."""
    from .boxes import check_box, lookup
    from .image_size import check_image_size

    h, w = image.shape[:2]
    box, k = args.bbox, None
    if boxes is not None:
        entry = lookup(boxes, path, args.bboxes)
        box, k = entry["bbox"], entry["K"]
    if args.intrinsics is not None:
        fx, fy, cx, cy = args.intrinsics
        k = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    if box is None:
        side = min(h, w)
        notes = [f"{path}: no hand box (--bbox, --bboxes): centre-cropped to its central "
                 f"{side} x {side} px square of the {w} x {h} px image; give the hand's box "
                 "for a crop around the hand"]
        size = check_image_size(h, w, str(path))
        return None, k, notes + ([size] if size else [])
    box, size = check_box(box, w, h, margin, str(path))
    return box, k, [size] if size else []


def _stems(files: list[Path]) -> list[str]:
    seen, out = {}, []
    for f in files:
        n = seen.get(f.stem, 0)
        seen[f.stem] = n + 1
        out.append(f.stem if n == 0 else f"{f.stem}-{n}")
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ..export.bundle import BundleError, load_bundle
    from ..refine.config import RefineConfig
    from .boxes import BoxError, read_bboxes
    from .outputs import write_glb, write_json, write_png

    console = Console(stderr=True, soft_wrap=True)
    if args.batch < 1:
        console.print(f"hoe-infer: --batch must be >= 1, got {args.batch}")
        return 2
    refine_config = None
    if args.refine:
        try:
            refine_config = RefineConfig(
                iterations=args.refine_iterations, samples=args.refine_samples,
                steps=args.refine_steps, cost=args.refine_cost, backend=args.refine_backend,
                device=args.refine_device, threads=args.threads)
        except ValueError as exc:
            console.print(f"hoe-infer: {exc}", markup=False)
            return 2
    boxes = None
    if args.bboxes is not None:
        try:
            boxes = read_bboxes(args.bboxes)
        except BoxError as exc:
            console.print(f"hoe-infer: --bboxes {exc}", markup=False)
            return 2
    margin = None
    if args.bbox is not None or boxes is not None:
        from ..data.synthetic import SynthConfig

        margin = SynthConfig.margin
    try:
        predictor = load_bundle(args.bundle, device=args.device)
    except BundleError as exc:
        console.print(f"hoe-infer: {exc}", markup=False)
        return 2
    files, skipped = list_inputs(args.inputs)
    if args.bboxes is not None:  # hoe-export-images keeps images.json beside its images
        files = [f for f in files if f.resolve() != Path(args.bboxes).resolve()]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stems = dict(zip(files, _stems(files), strict=True))
    done = 0
    with Progress(TextColumn("[bold]infer[/bold]"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("images", total=len(files))
        for lo in range(0, len(files), args.batch):
            images, names, crop_boxes, ks = [], [], [], []
            for f in files[lo:lo + args.batch]:
                try:
                    image = _read(f)
                    box, k, warnings = _crop_of(f, image, args, boxes, margin)
                except ValueError as exc:
                    skipped.append(str(exc))
                    bar.advance(task)
                    continue
                images.append(image)
                names.append(f)
                crop_boxes.append(box)
                ks.append(k)
                for line in warnings:
                    console.print(f"warning: {line}", markup=False)
            if not images:
                continue
            results = predictor.predict(images, K=ks, boxes=crop_boxes, refine=args.refine,
                                        refine_config=refine_config, batch_size=args.batch)
            for f, image, r in zip(names, images, results, strict=True):
                stem = out / stems[f]
                write_json(r, stem.with_suffix(".json"), source=str(f))
                write_png(r, stem.with_suffix(".png"), image)
                if not args.no_glb:
                    write_glb(r, stem.with_suffix(".glb"))
                if r.get("refine_error"):
                    console.print(f"warning: {f}: not refined: {r['refine_error']}",
                                  markup=False)
                elif r.get("refined") and not r["refined"]["held"]:
                    console.print(f"warning: {f}: {r['refined']['failure']}", markup=False)
                done += 1
                bar.advance(task)
    for line in skipped:
        console.print(f"skipped {line}", markup=False)
    console.print(f"hoe-infer: {done} image(s) processed, {len(skipped)} skipped, "
                  f"outputs in {out}", markup=False)
    return 0 if done else 1


if __name__ == "__main__":
    sys.exit(main())
