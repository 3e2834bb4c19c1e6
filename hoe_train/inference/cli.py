"""``hoe-infer``: images or folders of images -> per image a JSON, an overlay PNG and a GLB.

    hoe-infer IMAGES_OR_FOLDERS... --bundle BUNDLE --out DIR [--refine] [--batch 16]
              [--device cpu|cuda] [--intrinsics FX FY CX CY] [--no-glb]
              [--refine-iterations 30 --refine-samples 300 --refine-steps 120]
              [--refine-cost held|paper] [--refine-backend auto|mujoco|warp]
              [--refine-device cuda] [--threads T]

Folders are listed (not recursively, hidden files left out, sorted by name). Files that are not
readable images, and images under 32 px on the short side (the network's square crop is resized
to 256 x 256: below 32 px an 8x upsampling leaves nothing to see), are reported by name and
skipped; images under 256 px on the short side are processed with a warning (upsampled). With
--refine (``refine.service.refine_states``, as hoe-refine and eval.py), a state that cannot be
simulated (outside the physical bounds) is written unrefined, with a warning and its reason in
the JSON. Outputs are ``DIR/<stem>.json``, ``DIR/<stem>.png`` and ``DIR/<stem>.glb`` (stems made
unique with ``-1``, ``-2`` ...); keys and units of the JSON are in ``outputs.py``. Exit code 0
when at least one image was processed, 1 when none was, 2 for a bad bundle or arguments. """

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "list_inputs"]


def build_parser() -> argparse.ArgumentParser:
    from ..physics.backend import AUTO, backend_names
    from ..refine.config import COST_FORMS, RefineConfig
    from .image_size import IMAGE_SIZE, MIN_IMAGE_SIDE

    ap = argparse.ArgumentParser(prog="hoe-infer", description=__doc__.splitlines()[0])

    ap.add_argument("inputs", nargs="+",
                    help="image files or folders of images: at least "
                         f"{MIN_IMAGE_SIDE} px on the short side (smaller ones are skipped), "
                         f"warned about below {IMAGE_SIZE} px (upsampled to the network's "
                         f"{IMAGE_SIZE} x {IMAGE_SIZE} input)")
    ap.add_argument("--bundle", required=True, help="a folder written by hoe-export")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--refine", action="store_true", help="refine with the physics sampler")
    ap.add_argument("--batch", type=int, default=16, help="images per network batch")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                    default=None, help="pinhole intrinsics of the images [px]: gives the "
                    "palm's camera-frame translation")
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
                    help="MuJoCo C threads of --refine (default: all cores)")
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


def _read(path: Path) -> tuple:
    """((H, W, 3) uint8 RGB, a size warning or None), or raise ValueError naming the file (not
    a readable image, or too small: :func:`~hoe_train.inference.image_size.check_image_size`)."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    from .image_size import check_image_size

    try:
        with Image.open(path) as im:
            image = np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from exc
    return image, check_image_size(*image.shape[:2], str(path))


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
    try:
        predictor = load_bundle(args.bundle, device=args.device)
    except BundleError as exc:
        console.print(f"hoe-infer: {exc}", markup=False)
        return 2
    K = None
    if args.intrinsics is not None:
        fx, fy, cx, cy = args.intrinsics
        K = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    files, skipped = list_inputs(args.inputs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stems = dict(zip(files, _stems(files), strict=True))
    done = 0
    with Progress(TextColumn("[bold]infer[/bold]"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("images", total=len(files))
        for lo in range(0, len(files), args.batch):
            images, names = [], []
            for f in files[lo:lo + args.batch]:
                try:
                    image, warning = _read(f)
                    images.append(image)
                    names.append(f)
                    if warning:
                        console.print(f"warning: {warning}", markup=False)
                except ValueError as exc:
                    skipped.append(str(exc))
                    bar.advance(task)
            if not images:
                continue
            results = predictor.predict(images, K=None if K is None else [K] * len(images),
                                        refine=args.refine, refine_config=refine_config,
                                        batch_size=args.batch)
            for f, r in zip(names, results, strict=True):
                stem = out / stems[f]
                write_json(r, stem.with_suffix(".json"), source=str(f))
                write_png(r, stem.with_suffix(".png"))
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
