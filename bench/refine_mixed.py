"""Benchmark (issue 19): ``hoe-refine`` on scenes of distinct objects, per source tree.

    python bench/refine_mixed.py [--trees new=. old=.bench_old] [--scenes 64 1]
                                 [--iterations 30] [--samples 300] [--steps 120]
                                 [--backend warp] [--device cuda] [--data-dir DIR]
                                 [--out-dir DIR] [--no-warmup] [--run-timeout 600]

The input: ``max(--scenes)`` synthetic grasps with a DIFFERENT object in every scene, written as
a ``hoe-refine`` JSON input (``refine/io.py``). The default synthetic set draws from 62 objects
(the 22 CBF ones and 40 procedural) and repeats them, so the scenes come from
``synthetic.generate_columns`` with every sample a hand and an object and ``--random-objects``
(default 62) procedural objects beside the CBF ones: batches of 32 of seed ``--data-seed`` are
generated in order and the first sample of each object not seen before is kept, until there are
enough. Deterministic for the seed; the file is cached in ``--data-dir``, keyed by the settings.
Scene count n refines the first n of these scenes (``--limit``), so ``--scenes 1`` is one scene
alone.

Each source tree ``NAME=PATH`` (e.g. the working tree and an older commit unpacked with
``git archive COMMIT | tar -x -C PATH``) runs ``python -m hoe_train.refine.cli`` (before the
refine/ split of d32ffd0: ``hoe_train.physics.refine_cli``, found per tree) in a
subprocess of its own with ``PYTHONPATH=PATH`` first and ``PATH`` as the working folder (``-m``
puts the working folder first on sys.path), so every tree is measured on the same input in the
same run; the script checks which ``hoe_train`` each tree imports. Before the timed runs, each
tree's untimed warm-up (all scenes, 1 iteration of 8 samples of 10 steps) compiles Warp's kernels
into the cache (WARP_CACHE_PATH; a cold mujoco-warp compile is 50-100 s), so the first timed row
does not absorb it: one warm-up per scene count (1 iteration of 8 samples of 10 steps), since a
Model of other sizes may specialise other kernels. Timed runs go scene count by scene count,
smallest first, each tree in turn.

Columns: wall s is the subprocess's wall time (Python start-up, imports, loading the scenes and
their meshes, Warp's module load, writing the JSON), JSON s and scenes/s the run's own figures
(``seconds``, ``scenes_per_second``: the refinement alone), scenes/s (wall) the scenes over the
wall time; max |cost diff| is the largest difference of a scene's refined cost from the first
tree's run of the same scenes (mujoco-warp gathers contacts with float32 atomics, so on a GPU
two runs of the same code differ too: a record, not a check). Results: ``OUT_DIR/
refine_mixed.json`` (written at the end), the runs' JSONs and logs beside it.

CPU smoke test: ``--device cpu --iterations 1 --samples 4 --steps 5 --scenes 2``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import signal
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import cost_diff, git_commit, on_sigterm, print_log_tail, run_logged  # noqa: E402

_BATCH = 32  # generation batch (the scenes depend on it)


# hoe-refine's module, newest layout first (hoe_train/physics/refine_cli.py before d32ffd0)
_ENTRIES = ("hoe_train.refine.cli", "hoe_train.physics.refine_cli")


def _tree(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH, got {text!r}")
    root = Path(path).resolve()
    if _entry(root) is None:
        raise argparse.ArgumentTypeError(
            f"tree {name!r}: {root} holds no hoe_train/refine/cli.py nor "
            "hoe_train/physics/refine_cli.py (expected a source tree, e.g. from `git archive "
            "COMMIT | tar -x -C PATH`)")
    return name, root


def _entry(tree: Path) -> str | None:
    """The module of ``hoe-refine`` in source tree ``tree`` (None: none there)."""
    for mod in _ENTRIES:
        if (tree / (mod.replace(".", "/") + ".py")).is_file():
            return mod
    return None


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trees", type=_tree, nargs="+", default=None, metavar="NAME=PATH",
                    help="source trees to measure (default: new=<this checkout>)")
    ap.add_argument("--scenes", type=int, nargs="+", default=[64, 1])
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--batch-scenes", type=int, default=64)
    ap.add_argument("--backend", choices=("warp", "mujoco"), default="warp")
    ap.add_argument("--device", default="cuda", help="for --backend warp: cuda or cpu")
    ap.add_argument("--seed", type=int, default=0, help="hoe-refine's --seed")
    ap.add_argument("--data-seed", type=int, default=0, help="the synthetic scenes' seed")
    ap.add_argument("--random-objects", type=int, default=62,
                    help="procedural objects beside the 22 CBF ones to draw from (at most 62 "
                         "for seed 0: the mesh of procedural object 62, a thin capsule, is "
                         "not a closed solid)")
    ap.add_argument("--data-dir", default=None,
                    help="where the input JSON is written and reused (default: "
                         "$TMPDIR/hoe_refine_mixed)")
    ap.add_argument("--out-dir", default=None,
                    help="results, the runs' output JSONs and logs (default: a temporary folder)")
    ap.add_argument("--no-warmup", action="store_true", help="skip the untimed compile runs")
    ap.add_argument("--run-timeout", type=float, default=600.0,
                    help="seconds one hoe-refine run may take")
    return ap


def mixed_input(data_dir: Path, count: int, seed: int = 0, random_objects: int = 62) -> Path:
    """A ``hoe-refine`` JSON input of ``count`` synthetic grasps, each with an object no earlier
    scene has (see the module docstring), cached in ``data_dir``; its path. Scene fields: beta,
    theta, phi, and the object's catalogue mesh, mass [kg], friction, rotation and position [m]
    relative to the palm centre (what ``refine.io`` reads from a canonical dataset)."""
    from hoe_train.atomic import atomic_open
    from hoe_train.data.synthetic import GENERATOR_VERSION, SynthConfig, generate_columns

    if count > 22 + random_objects:
        raise SystemExit(f"refine_mixed: {count} distinct objects wanted, the catalogue has "
                         f"22 + --random-objects {random_objects}")
    path = Path(data_dir) / (f"mixed-g{GENERATOR_VERSION}-n{count}-seed{seed}-r{random_objects}"
                             f"-b{_BATCH}.json")
    if path.is_file():
        return path
    cfg = SynthConfig(hand_only=0.0, object_only=0.0, n_random_objects=random_objects)
    scenes, seen = [], set()
    batch = 0
    while len(scenes) < count:
        if batch * _BATCH > 50 * (22 + random_objects):
            raise SystemExit(f"refine_mixed: {len(scenes)} distinct objects after {batch} "
                             "batches")
        cols = generate_columns(seed, batch, _BATCH, cfg, device="cpu")
        for b, oid in enumerate(cols["object_id"]):
            if oid in seen or len(scenes) == count:
                continue
            seen.add(oid)
            scenes.append(dict(
                name=f"{cols['sample_id'][b]}_{oid}", beta=cols["beta"][b].tolist(),
                theta=cols["theta"][b].tolist(), phi=cols["phi"][b].tolist(),
                object=dict(mesh=cols["object_mesh"][b], mass=float(cols["object_mass"][b]),
                            friction=float(cols["object_friction"][b]),
                            rotation=cols["object_rotation"][b].tolist(),
                            position=(cols["object_centre_3d"][b]
                                      - cols["palm_centre"][b]).tolist())))
        batch += 1
    with atomic_open(path, "w") as f:
        json.dump({"scenes": scenes}, f)
    return path


def _env(tree: Path) -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _imported_from(tree: Path, log: Path, timeout: float) -> Path | None:
    """The folder of the ``hoe_train`` a run in ``tree`` imports (None if it failed)."""
    rc = run_logged([sys.executable, "-c", "import hoe_train; print(hoe_train.__file__)"],
                    _env(tree), log, timeout, cwd=tree)
    if rc != 0:
        return None
    return Path(log.read_text().strip().splitlines()[-1]).resolve().parent


def _refine(args, tree: Path, data: Path, out: Path, log: Path, limit: int, *,
            iterations: int, samples: int, steps: int) -> tuple[int | None, float]:
    """One ``hoe-refine`` run of ``tree`` in a subprocess (its own process group, killed on a
    timeout, Ctrl-C or SIGTERM); (exit code or None on timeout, wall seconds)."""
    cmd = [sys.executable, "-m", _entry(tree), str(data), "--out", str(out),
           "--backend", args.backend, "--iterations", str(iterations), "--samples",
           str(samples), "--steps", str(steps), "--batch-scenes", str(args.batch_scenes),
           "--seed", str(args.seed), "--limit", str(limit)]
    if args.backend == "warp":
        cmd += ["--device", args.device]
    t0 = time.perf_counter()
    rc = run_logged(cmd, _env(tree), log, args.run_timeout,
                    header=f"$ cd {tree} && PYTHONPATH={tree}:... {shlex.join(cmd)}\n", cwd=tree)
    return rc, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    signal.signal(signal.SIGTERM, on_sigterm)
    trees = dict(args.trees or [("new", ROOT)])
    if len(trees) != len(args.trees or [1]):
        raise SystemExit("refine_mixed: two trees with one name")
    counts = sorted(dict.fromkeys(args.scenes))
    if counts[0] < 1:
        raise SystemExit(f"refine_mixed: --scenes must be >= 1, got {args.scenes}")
    print(f"# refine_mixed: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, "
          f"commit {git_commit()}")
    print(f"# command: python bench/refine_mixed.py {shlex.join(argv or sys.argv[1:])}")
    for name, tree in trees.items():
        print(f"# tree {name}: {tree} (commit {git_commit(tree)})")
    t0 = time.perf_counter()
    data_dir = Path(args.data_dir or Path(tempfile.gettempdir()) / "hoe_refine_mixed")
    data = mixed_input(data_dir, counts[-1], args.data_seed, args.random_objects)
    objects = [s["object"]["mesh"] for s in json.loads(data.read_text())["scenes"]]
    print(f"# input ready in {time.perf_counter() - t0:.1f} s: {data} ({len(objects)} scenes, "
          f"{len(set(objects))} distinct objects)")
    out_dir = Path(args.out_dir or tempfile.mkdtemp(prefix="hoe_refine_mixed_"))
    out_dir.mkdir(parents=True, exist_ok=True)
    device = f" --device {args.device}" if args.backend == "warp" else ""
    settings = (f"--backend {args.backend}{device}"
                f", K={args.iterations} N={args.samples} T={args.steps}, batch-scenes "
                f"{args.batch_scenes}")
    print(f"# hoe-refine {settings}")

    for name, tree in trees.items():
        got = _imported_from(tree, out_dir / f"import_{name}.log", 120)
        if got != tree / "hoe_train":
            print(f"# tree {name}: imports hoe_train from {got}, not {tree / 'hoe_train'}",
                  file=sys.stderr)
            return 1
        for n in ([] if args.no_warmup else counts):
            log = out_dir / f"warmup_{name}_{n}.log"
            rc, wall = _refine(args, tree, data, out_dir / f"warmup_{name}_{n}.json", log, n,
                               iterations=1, samples=8, steps=10)
            if rc != 0:
                why = f"timed out after {args.run_timeout:.0f} s" if rc is None else f"exit {rc}"
                print_log_tail(f"warm-up of {name}, {n} scenes", why, log)
                return 1
            print(f"# warm-up {name}, {n} scenes (kernel compile or cache load): {wall:.1f} s")

    rows = []
    for n in counts:
        base, base_tree = None, None
        for name, tree in trees.items():
            out, log = out_dir / f"refine_{name}_{n}.json", out_dir / f"refine_{name}_{n}.log"
            out.unlink(missing_ok=True)
            rc, wall = _refine(args, tree, data, out, log, n, iterations=args.iterations,
                               samples=args.samples, steps=args.steps)
            row = dict(tree=name, scenes=n, wall_seconds=wall)
            if rc != 0 or not out.is_file():
                row["error"] = (f"timed out after {args.run_timeout:.0f} s" if rc is None
                                else f"exit {rc}")
                print_log_tail(f"{name}, {n} scenes", row["error"], log)
            else:
                payload = json.loads(out.read_text())
                costs = [s["cost"] for s in payload["scenes"]]
                row.update(json_seconds=payload["seconds"], sps=payload["scenes_per_second"],
                           costs=costs, backend=payload["backend"])
                if base is None:  # the first tree that finished this count
                    base, base_tree = costs, name
                row["max_cost_diff"] = cost_diff(costs, base)[0]
                row["compared_with"] = base_tree
                print(f"# {name}, {n} scenes: {wall:.1f} s wall, {payload['seconds']:.1f} s in "
                      f"the run, {payload['scenes_per_second']:.3f} scenes/s")
            rows.append(row)

    first = next(iter(trees))
    print(f"\nhoe-refine {settings}; cost diff vs the first tree that finished "
          f"({first} when it did):\n")
    print("| tree | scenes | wall s | JSON s | scenes/s (JSON) | scenes/s (wall) | "
          "max abs cost diff |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['tree']} | {r['scenes']} | {r['error']} | | | | |")
            continue
        d = r["max_cost_diff"]
        print(f"| {r['tree']} | {r['scenes']} | {r['wall_seconds']:.1f} | "
              f"{r['json_seconds']:.1f} | {r['sps']:.3f} | {r['scenes'] / r['wall_seconds']:.3f} "
              f"| {'n/a' if r['compared_with'] == r['tree'] else f'{d:.3g}'} |")
    from hoe_train.refine.io import write_results  # atomic, non-finite -> null

    summary = dict(format="bench.refine_mixed/1", commit=git_commit(), input=str(data),
                   trees={k: str(v) for k, v in trees.items()},
                   tree_commits={k: git_commit(v) for k, v in trees.items()},
                   sampler=dict(iterations=args.iterations, samples=args.samples,
                                steps=args.steps), backend=args.backend, device=args.device,
                   batch_scenes=args.batch_scenes, rows=rows)
    write_results(out_dir / "refine_mixed.json", summary)
    print(f"\n# wrote {out_dir / 'refine_mixed.json'}")
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
