"""``hoe-export``: a training checkpoint -> an inference bundle (see ``bundle.py``).

    hoe-export CKPT --out BUNDLE [--onnx] [--torchscript] [--joint-regressor PT] [--force]
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from ..cli_args import HelpFormatter

    ap = argparse.ArgumentParser(prog="hoe-export", description=__doc__.splitlines()[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("checkpoint", help="a HOEModule Lightning checkpoint (.ckpt)")
    ap.add_argument("--out", required=True, help="the bundle folder to write")
    ap.add_argument("--onnx", action="store_true",
                    help="also export net.onnx (needs onnx; parity checked with onnxruntime)")
    ap.add_argument("--torchscript", action="store_true",
                    help="also export net.torchscript.pt, checked against PyTorch")
    ap.add_argument("--joint-regressor", default=None,
                    help="a joint_regressor.pt to bundle instead of the checkpoint's own")
    ap.add_argument("--force", action="store_true", help="replace an existing bundle")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .bundle import BundleError, read_config, write_bundle

    jr = None
    try:
        if args.joint_regressor is not None:
            from ..models.joint_regressor import load_joint_regressor

            jr = load_joint_regressor(args.joint_regressor)
        out = write_bundle(args.checkpoint, args.out, onnx=args.onnx,
                           torchscript=args.torchscript, joint_regressor=jr, force=args.force)
    except (BundleError, FileNotFoundError, ValueError) as exc:
        print(f"hoe-export: {exc}", file=sys.stderr)
        return 2
    cfg = read_config(out)
    print(f"hoe-export: wrote {out} ({cfg['format']}, stage {cfg['stage']})")
    for name, info in cfg["exports"].items():
        diff = info.get("max_abs_diff")
        print(f"  {name}: {info['file']}, "
              + (f"max |diff| {diff:.3g} vs PyTorch" if diff is not None else "")
              + f" ({info['checked']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
