"""Benchmark: the start-up of every console script, as the wall time of ``SCRIPT --help``.

    python bench/cli_startup.py [--src TREE [TREE ...]] [--python PY] [--repeats 5]
                                [--installed]

For each console script of ``TREE/pyproject.toml`` ``[project.scripts]`` (default: this
checkout) the command is ``PY -c "from MODULE import main; ..." --help``, run in TREE with
``PYTHONPATH=TREE``, so one interpreter times any source tree, e.g. an old commit unpacked with
``git archive``. ``--installed`` times ``<PY's bin folder>/SCRIPT --help`` instead: the installed
entry points, which import whatever hoe_train the environment is installed from, not TREE. The
reference is ``PY -c "import numpy"`` in the same environment. The commands run interleaved (one
of each per round, after an untimed warm-up round that also writes the .pyc files); each must
exit 0 and print its usage. Several ``--src`` trees are timed in the same rounds, command by
command, so before and after see the same load. Printed, as a Markdown table: per tree the
median (and minimum) wall time over ``--repeats`` rounds and the median's ratio to that tree's
reference median.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import ROOT, git_commit  # noqa: E402

REFERENCE = "import numpy"


def commands(src: Path, python: str, installed: bool) -> dict[str, list[str]]:
    """{label: argv}: the reference first, then one per console script of ``src``."""
    with open(src / "pyproject.toml", "rb") as f:
        scripts = tomllib.load(f)["project"]["scripts"]
    cmds = {f"`python -c \"{REFERENCE}\"`": [python, "-c", REFERENCE]}
    for name, target in sorted(scripts.items()):
        module, _, func = target.partition(":")
        if installed:
            cmds[f"`{name} --help`"] = [str(Path(python).parent / name), "--help"]
        else:
            code = f"import sys; from {module} import {func}; sys.argv[0] = {name!r}; " \
                   f"sys.exit({func}())"
            cmds[f"`{name} --help`"] = [python, "-c", code, "--help"]
    return cmds


def wall_time(argv: list[str], env: dict, cwd: Path) -> float:
    """Seconds ``argv`` took, run in ``cwd`` (``python -c`` puts it first on sys.path); SystemExit
    with its output when it fails or prints no usage."""
    t0 = time.perf_counter()
    run = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - t0
    if run.returncode != 0 or ("--help" in argv and "usage:" not in run.stdout):
        raise SystemExit(f"cli_startup: {argv} exited {run.returncode}:\n{run.stdout}"
                         f"{run.stderr}")
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, nargs="+", default=[ROOT],
                    help="the source trees to time, interleaved (e.g. before and after)")
    ap.add_argument("--python", default=sys.executable, help="the interpreter")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--installed", action="store_true",
                    help="time the installed console scripts next to --python")
    args = ap.parse_args()
    srcs = [s.resolve() for s in args.src]
    if args.installed and len(srcs) > 1:
        ap.error("--installed times one environment's scripts: give one --src")
    columns = []  # (src, env, {label: argv})
    for src in srcs:
        env = dict(os.environ)
        if not args.installed:
            env["PYTHONPATH"] = os.pathsep.join([str(src), *filter(None, [env.get("PYTHONPATH")])])
        columns.append((src, env, commands(src, args.python, args.installed)))
    rows = list(dict.fromkeys(label for *_, cmds in columns for label in cmds))
    times: dict[tuple[int, str], list[float]] = {}
    load = os.getloadavg()[0]
    for _ in range(args.repeats + 1):  # the first round is the untimed warm-up (.pyc files)
        for label in rows:
            for i, (src, env, cmds) in enumerate(columns):
                if label in cmds:
                    times.setdefault((i, label), []).append(wall_time(cmds[label], env, src))
    how = "installed scripts" if args.installed else "python -c in SRC with PYTHONPATH=SRC"
    print(f"# cli_startup: python {args.python}, {how}, median (min) of {args.repeats} rounds, "
          f"interleaved; load average {load:.1f} -> {os.getloadavg()[0]:.1f}")
    for i, (src, *_) in enumerate(columns):
        print(f"# SRC {i + 1}: {src} (commit {git_commit(src)})")
    head = "".join(f" SRC {i + 1} s | ratio |" for i in range(len(columns)))
    print(f"\n| command |{head}\n|---|" + "---|---|" * len(columns))
    for label in rows:
        cells = ""
        for i in range(len(columns)):
            ts = times.get((i, label), [None])[1:]
            if not ts:
                cells += " - | - |"
                continue
            ref = statistics.median(times[(i, rows[0])][1:])
            med = statistics.median(ts)
            cells += f" {med:.2f} ({min(ts):.2f}) | {med / ref:.1f} |"
        print(f"| {label} |{cells}")


if __name__ == "__main__":
    main()
