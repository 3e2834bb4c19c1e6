"""hoe-convert: convert a public hand-object dataset into the canonical format.

    hoe-convert NAME --root DIR --mano DIR_OR_FILE [DIR_OR_FILE ...] --out DIR [--split S]
                [-o KEY=VALUE ...] [--[no-]fix-left-shapedirs] [--workers 2]
                [--shard-frames 256] [--resume] [--max-distance-mm [MM]] [--stop-on-error]
                [--limit N] [--margin 1.3] [--no-progress]
    hoe-convert NAME --help-options

NAME is a registered dataset (freihand, dexycb, ho3d, contactpose, grab, obman) or
``module:Class`` naming a DatasetParser subclass of your own. ``-o KEY=VALUE`` sets one of the
parser's options (its constructor's keywords, e.g. ``-o shapenet=/data/ShapeNetCore.v2`` for
ObMan, ``-o frame_step=10`` for GRAB; ``--help-options`` lists them with their defaults). VALUE
is read as YAML (``5``, ``0.6``, ``true``, ``null``, ``[kinect2_left, kinect2_right]``), except
that a value with a path separator (or ``~``, ``.``, ``..``) stays a string; a single value for
a list option becomes a one-element list. ``--mano`` takes the folder holding MANO_RIGHT.pkl /
MANO_LEFT.pkl (or .npz copies), or the files themselves; only the sides the dataset needs must
be there. The left model is loaded with the usual shapedirs fix only if the parser says its
annotations used it (``fix_left_shapedirs``; no built-in dataset does), or with
``--fix-left-shapedirs``. ``--max-distance-mm`` alone is the paper's 5 mm filter. Frames that
cannot be converted are skipped and listed by reason in the closing summary (with what the
parser left out while listing frames; ``--stop-on-error`` stops at the first instead). An
interrupted run is finished with ``--resume``.

Exit status: 0 when the output holds converted frames, 1 when none was converted, 2 for a usage
or input error (one line on stderr; among them a root that is not the dataset or where the
parser lists no frame, naming what was expected there), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import re
import sys
import warnings
from pathlib import Path

__all__ = ["build_parser", "describe_options", "load_mano_models", "main", "parse_options",
           "parser_options"]

_MANO_NAMES = {"right": ("MANO_RIGHT.pkl", "MANO_RIGHT.npz"),
               "left": ("MANO_LEFT.pkl", "MANO_LEFT.npz")}
_PATHLIKE = re.compile(r"[/\\]|^~|^\.\.?$")  # a path separator, a home, "." or ".."
_SEQUENCE = re.compile(r"\b(tuple|list|Sequence)\[")


def build_parser() -> argparse.ArgumentParser:
    from ...cli_args import HelpFormatter
    from .registry import available

    ap = argparse.ArgumentParser(prog="hoe-convert", description=__doc__.splitlines()[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("name", metavar="NAME",
                    help=f"dataset: {', '.join(available())}, or module:Class")
    ap.add_argument("--root", type=Path, help="the dataset's top folder (required)")
    ap.add_argument("--mano", nargs="+", type=Path, metavar="DIR_OR_FILE",
                    help="folder with MANO_RIGHT.pkl / MANO_LEFT.pkl (or .npz), or the files "
                    "(required)")
    ap.add_argument("--out", type=Path, help="output folder, new or --resume (required)")
    ap.add_argument("--split", default=None, help="the dataset's split (default: the parser's)")
    ap.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE",
                    help="a parser option (repeatable; VALUE is YAML, paths stay strings); "
                    "see --help-options")
    ap.add_argument("--help-options", action="store_true",
                    help="list NAME's options with their defaults, and exit")
    ap.add_argument("--fix-left-shapedirs", action=argparse.BooleanOptionalAction,
                    default=None, help="load MANO_LEFT with the usual shapedirs fix (default: "
                    "as the parser's annotations were made; off for every built-in dataset)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (1: none)")
    ap.add_argument("--shard-frames", type=int, default=256, help="frames per chunk / shard")
    ap.add_argument("--resume", action="store_true", help="finish an interrupted conversion")
    ap.add_argument("--max-distance-mm", type=float, nargs="?", const=5.0, default=None,
                    metavar="MM", help="skip frames whose hand is farther than MM from the "
                    "object (alone: 5, the paper's filter)")
    ap.add_argument("--stop-on-error", action="store_true",
                    help="stop at the first frame that cannot be converted")
    ap.add_argument("--limit", type=int, default=None, help="the first N frames only")
    ap.add_argument("--margin", type=float, default=1.3,
                    help="crop side over the hand-object box's longer side")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def _parser_class(name: str):
    from .registry import DatasetParser, get_parser

    if ":" not in name:
        return get_parser(name)
    module, _, attr = name.partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"cannot load dataset parser {name!r}: {e}") from None
    if not (isinstance(cls, type) and issubclass(cls, DatasetParser)):
        raise ValueError(f"{name!r} is not a DatasetParser subclass")
    return cls


def parser_options(cls) -> dict[str, inspect.Parameter]:
    """The options of parser class ``cls``: its constructor's keywords other than root and
    split, by name (a ``**kwargs`` catch-all is not listed)."""
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]  # past self
    return {p.name: p for p in params if p.name not in ("root", "split") and p.kind in
            (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def _value(key: str, text: str, param: inspect.Parameter | None):
    """``text`` as the value of option ``key`` (module docstring), checked against the
    parameter's default: an integer for an int, a number for a float, true / false for a bool."""
    import yaml

    if _PATHLIKE.search(text) and not text.lstrip().startswith(("[", "{")):
        value = text
    else:
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"option {key}={text!r}: not a YAML value "
                             f"({getattr(e, 'problem', None) or e})") from None
        if not isinstance(value, str | int | float | bool | list | dict) and value is not None:
            value = text  # a date or another YAML type: keep what was written
    if param is None:
        return tuple(value) if isinstance(value, list) else value
    default, ann = param.default, "" if param.annotation is param.empty else str(param.annotation)
    sequence = isinstance(default, tuple | list) or bool(_SEQUENCE.search(ann))
    if isinstance(value, list):
        return tuple(value)
    if sequence and isinstance(value, str | int | float):
        return (value,)
    want = None
    if isinstance(default, bool):
        want = None if isinstance(value, bool) else "true or false"
    elif isinstance(default, int):
        want = None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    elif isinstance(default, float):
        try:  # float(): also "1e-3", which YAML 1.1 reads as a string
            value = float(value) if not isinstance(value, bool) else None
        except (TypeError, ValueError):
            value = None
        want = "a number" if value is None else None
    elif (isinstance(default, str) or re.search(r"\b(str|Path)\b", ann)) and \
            isinstance(value, int | float | bool):
        value = text  # a name or path that YAML read as a number
    if want is not None:
        raise ValueError(f"option {key}={text!r}: expected {want} (default {default!r})")
    return value


def parse_options(cls, items: list[str]) -> dict:
    """``-o KEY=VALUE`` strings -> constructor keywords of parser class ``cls``; ValueError
    naming the key (and listing the accepted ones) for an unknown, repeated or bad option."""
    params = parser_options(cls)
    open_ended = any(p.kind is p.VAR_KEYWORD for p in
                     inspect.signature(cls.__init__).parameters.values())
    name = getattr(cls, "name", "") or cls.__qualname__
    out: dict = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not eq or not key:
            raise ValueError(f"-o {item!r}: expected KEY=VALUE")
        if key in ("root", "split"):
            raise ValueError(f"-o {key}: use --{key}")
        if key not in params and not open_ended:
            accepted = ", ".join(params) or "none"
            raise ValueError(f"{name}: unknown option {key!r}; accepted options: {accepted} "
                             f"(hoe-convert {name} --help-options)")
        if key in out:
            raise ValueError(f"-o {key}: given twice")
        out[key] = _value(key, text.strip(), params.get(key))
    return out


def describe_options(cls) -> str:
    """What ``--help-options`` prints: split, each option with its default and type, the left
    shapedirs setting and the parser's docstring."""
    name = getattr(cls, "name", "") or cls.__qualname__
    split = inspect.signature(cls.__init__).parameters.get("split")
    rows = [(n, "(required)" if p.default is p.empty else repr(p.default),
             "" if p.annotation is p.empty else str(p.annotation))
            for n, p in parser_options(cls).items()]
    lines = [f"hoe-convert {name}: options, set with -o KEY=VALUE (VALUE is YAML: 5, 0.6, true, "
             "null, [a, b]; paths stay strings)"]
    if rows:
        w0, w1 = (max(len(r[i]) for r in rows) for i in (0, 1))
        lines += [f"  {n:<{w0}}  {d:<{w1}}  {a}".rstrip() for n, d, a in rows]
    else:
        lines.append("  (none)")
    if split is not None and split.default is not split.empty:
        lines.append(f"--split: {split.default!r} by default; one of "
                     f"{', '.join(getattr(cls, 'splits', ()))}")
    lines.append(f"left MANO: fix_left_shapedirs={getattr(cls, 'fix_left_shapedirs', False)} "
                 "(override with --[no-]fix-left-shapedirs)")
    doc = inspect.getdoc(cls)
    return "\n".join(lines + (["", doc] if doc else []))


def load_mano_models(paths, *, fix_left_shapedirs: bool = False) -> dict:
    """{side: ManoModel} from folders (MANO_RIGHT/LEFT .pkl or .npz in them) and files; the
    side of a file comes from its name, which its geometry must confirm, or from its geometry
    (:func:`hoe_train.mano.load_mano`; a file that is no usable MANO model raises
    :class:`~hoe_train.mano.ManoFileError`). fix_left_shapedirs: load a left model with the
    usual shapedirs fix."""
    from hoe_train.mano import load_mano

    files = []
    for p in map(Path, paths):
        if p.is_dir():
            found = [p / n for names in _MANO_NAMES.values() for n in names if (p / n).is_file()]
            if not found:
                raise ValueError(f"{p}: no MANO file here (expected MANO_RIGHT.pkl and/or "
                                 "MANO_LEFT.pkl, or .npz copies)")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ValueError(f"--mano {p}: no such file or folder")
    models = {}
    for f in files:
        model = load_mano(f, fix_left_shapedirs=fix_left_shapedirs)
        if model.side in models:
            raise ValueError(f"{f}: a second {model.side} MANO model (the first was "
                             f"{models[model.side].path})")
        models[model.side] = model
    return models


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from hoe_train.mano import ManoFileError, UnsafePickleError

    from ..shards import DatasetError
    from .frame import DatasetRootError
    from .pipeline import ConvertError, convert

    def fail(msg) -> int:
        print(f"hoe-convert: {msg}", file=sys.stderr)
        return 2

    try:
        cls = _parser_class(args.name)
        if args.help_options:
            print(describe_options(cls))
            return 0
        missing = [f"--{n}" for n in ("root", "mano", "out") if getattr(args, n) is None]
        if missing:
            ap.error(f"the following arguments are required: {', '.join(missing)}")
        kw = parse_options(cls, args.option)
        if args.split is not None:
            kw["split"] = args.split
        try:
            parser = cls(args.root, **kw)
        except TypeError as e:  # a value of the wrong kind for the parser
            raise ValueError(f"{args.name}: bad option value ({e})") from None
        fix = cls.fix_left_shapedirs if args.fix_left_shapedirs is None else \
            args.fix_left_shapedirs
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mano = load_mano_models(args.mano, fix_left_shapedirs=fix)
        for w in caught:
            print(f"hoe-convert: warning: {w.message}", file=sys.stderr)
        summary = convert(parser, mano, args.out, workers=args.workers,
                          shard_frames=args.shard_frames, resume=args.resume,
                          max_distance_mm=args.max_distance_mm,
                          on_error="stop" if args.stop_on_error else "skip",
                          progress=not args.no_progress, limit=args.limit, margin=args.margin)
    except KeyError as e:  # unknown dataset name
        return fail(e.args[0] if e.args else e)
    except (DatasetRootError, DatasetError, ConvertError, ManoFileError, UnsafePickleError,
            ValueError, OSError) as e:
        return fail(e)
    except KeyboardInterrupt:
        print(f"hoe-convert: interrupted; finished chunks are kept in {args.out}, rerun with "
              "--resume to go on", file=sys.stderr)
        return 130
    print(summary)
    return 0 if summary.converted > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
