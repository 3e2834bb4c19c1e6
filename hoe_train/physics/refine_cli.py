"""``hoe-refine``: stability-driven refinement of estimated hand-object states (paper Sec. 3.2).

    hoe-refine INPUT --out RESULTS.json [--backend mujoco|warp] [--device cpu|cuda]
               [--iterations 30] [--samples 300] [--steps 120] [--dof 20|45] [--seed 0]
               [--objective stability|displacement] [--without TERM ...]
               [--object mesh|ellipsoid] [--links ellipsoid|mesh] [--batch-scenes 64]
               [--limit N] [--threads T] [--workers N|auto] [--devices cuda:0,cuda:1|all]

INPUT is a JSON file of states or a canonical-format dataset folder (see ``refine_io.py``).
The output JSON holds, per scene, the refined pose (vartheta, root translation, theta), the cost
and each of its terms before and after, the per-iteration history, the contact points and forces
of the refined state, and the run's settings. Scenes are refined in batches of
``--batch-scenes`` (all their samples in one backend launch). The file is written atomically at
the end; an interrupted run (Ctrl-C) or a failed one writes nothing (a file already at --out is
left as it was).

Bad input refuses the whole run before anything is simulated: every scene is built and checked
first (shapes, finite values, and every radius, mass and friction and the object's distance
within the physical bounds ``config.BOUNDS``), and each bad scene is listed by name and index
(exit code 2). A scene whose every rollout failed (cost inf; the result is its estimate) is
named in a warning.

Several workers (``shard.py``): ``--workers N`` spawns N processes, each refining a contiguous
shard of the scenes with the same settings and seed; the results are merged back into input
order. Each scene draws from its own random stream (keyed by the seed and its input index), so
a scene's result does not depend on ``--workers`` or ``--batch-scenes``. With ``--backend warp``
on CUDA, ``--workers auto`` (or ``--devices all``) runs one process per visible GPU, each pinned
to its card by CUDA_VISIBLE_DEVICES, and ``--devices cuda:0,cuda:2`` picks the cards; with
MuJoCo C, N processes share the cores (``--threads`` each, default cores / N; ``auto``: one
process on all cores). A worker's error fails the whole run with its message (exit code 1).

``--links mesh`` is the paper's Table 3 ablation "w/o Ellipsoids": the hand links collide with
the convex hulls of mesh segments (a JSON scene's ``link_points``, else the smoothed
ellipsoid-hand mesh split by link, see ``link_meshes.py``) instead of their ellipsoids.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable

from .decompose import OBJECT_MODES

__all__ = ["main", "build_parser"]

_TERMS = ("object_translation", "object_rotation", "hand_pose", "hand_translation", "force",
          "torque", "contacts")


def _flag(parse: Callable):
    """An argparse ``type`` that shows ``parse``'s ValueError message as the flag's error."""

    def convert(text: str):
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from exc

    convert.__name__ = parse.__name__
    return convert


def build_parser() -> argparse.ArgumentParser:
    from .config import BOUNDS
    from .shard import parse_devices, parse_workers

    b = BOUNDS
    ap = argparse.ArgumentParser(
        prog="hoe-refine", description=__doc__.splitlines()[0],
        epilog="Every scene is checked before anything is simulated; one outside these bounds "
               f"refuses the run (exit 2), naming it: hand link radii {b.hand_radius} m, object "
               f"radii / half-extents {b.object_radius} m, object mass {b.object_mass} kg, "
               f"friction {b.friction}, object within {b.object_distance} m of the palm.")
    ap.add_argument("input", help="a JSON file of states or a canonical-format dataset folder")
    ap.add_argument("--out", required=True, help="the results JSON to write")
    ap.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco",
                    help="mujoco: MuJoCo C on CPU threads; warp: mujoco-warp (CPU or CUDA)")
    ap.add_argument("--device", default=None, help="for --backend warp: cpu or cuda")
    ap.add_argument("--threads", type=int, default=None,
                    help="MuJoCo C threads per worker (default: the cores divided among the "
                         "workers)")
    ap.add_argument("--workers", type=_flag(parse_workers), default=None, metavar="N|auto",
                    help="worker processes (default 1, or one per --devices entry); auto: one "
                         "per visible GPU with --backend warp on CUDA, else 1")
    ap.add_argument("--devices", type=_flag(parse_devices), default=None,
                    metavar="cuda:0,cuda:1|all",
                    help="for --backend warp: the GPUs to spread the scenes over, one worker "
                         "process each (all: every visible GPU)")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--dof", type=int, choices=(20, 45), default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objective", choices=("stability", "displacement"), default="stability")
    ap.add_argument("--without", nargs="*", default=[], choices=_TERMS, metavar="TERM",
                    help=f"cost terms to switch off (ablations): {', '.join(_TERMS)}")
    ap.add_argument("--object", choices=OBJECT_MODES, default="mesh", dest="object_mode",
                    help="collide with the object's mesh (mesh: its convex hull if convex, "
                         "else a V-HACD convex decomposition; hull or decompose: always that) "
                         "or its ellipsoid")
    ap.add_argument("--links", choices=("ellipsoid", "mesh"), default="ellipsoid",
                    help="hand links collide with their ellipsoids, or with the convex hulls "
                         "of mesh segments (the paper's 'w/o Ellipsoids' ablation)")
    ap.add_argument("--batch-scenes", type=int, default=64)
    ap.add_argument("--limit", type=int, default=None, help="refine the first N scenes only")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except KeyboardInterrupt:  # Ctrl-C: the workers are stopped, the output never written
        print("hoe-refine: interrupted; nothing written", file=sys.stderr)
        return 130


def _run(args) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from .backend_mujoco import MujocoBackend
    from .backend_warp import WarpBackend
    from .config import CostConfig, PhysicsConfig, SamplerConfig
    from .refine_io import InputError, load_scenes, write_results
    from .scene import vartheta_to_theta_np
    from .shard import ShardError, make_jobs, merge, plan_workers, refine_shard, run_workers

    console = Console(stderr=True)
    plan = dict(device=args.device, workers=args.workers, devices=args.devices,
                threads=args.threads)
    try:
        sampler_cfg = SamplerConfig(iterations=args.iterations, samples=args.samples,
                                    steps=args.steps, dof=args.dof, seed=args.seed)
        cost_cfg = CostConfig(objective=args.objective, **{t: False for t in args.without})
        if args.batch_scenes < 1:
            raise ValueError(f"--batch-scenes must be >= 1, got {args.batch_scenes}")
        plan_workers(args.backend, **plan)  # bad flags fail before the input is read
        scenes, skipped = load_scenes(args.input, dof=args.dof, object_mode=args.object_mode,
                                      limit=args.limit, links=args.links)
        specs = plan_workers(args.backend, n_scenes=len(scenes) or None, **plan)
    except (InputError, ValueError) as exc:
        print(f"hoe-refine: {exc}", file=sys.stderr)
        return 2
    if not scenes:
        print(f"hoe-refine: {args.input}: no scene to refine ({len(skipped)} skipped: "
              f"{'; '.join(skipped[:3])})", file=sys.stderr)
        return 2
    physics = PhysicsConfig()
    backend_name = MujocoBackend.name if args.backend == "mujoco" else WarpBackend.name
    jobs = make_jobs(scenes, specs, sampler_cfg, cost_cfg, physics, args.batch_scenes)
    t0 = time.perf_counter()
    try:
        with Progress(TextColumn("[bold]refine[/bold] {task.description}"), BarColumn(),
                      TextColumn("{task.completed}/{task.total} iterations"),
                      TimeElapsedColumn(), console=console, transient=False) as bar:
            task = bar.add_task(f"{len(scenes)} scenes, {len(jobs)} worker"
                                f"{'s' if len(jobs) > 1 else ''}",
                                total=sum(j.n_batches for j in jobs) * args.iterations)
            if len(jobs) == 1:
                parts = [(refine_shard(jobs[0], progress=lambda: bar.advance(task)),
                          time.perf_counter() - t0)]
            else:
                parts = run_workers(jobs, progress=lambda worker: bar.advance(task))
    except ShardError as exc:
        if exc.remote_traceback:
            print(exc.remote_traceback.rstrip(), file=sys.stderr)
        print(f"hoe-refine: {exc}; nothing written", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - t0
    merged = merge(len(scenes), [results for results, _ in parts])

    out_scenes = []
    for scene, (_, res, contacts) in zip(scenes, merged, strict=True):
        out_scenes.append(dict(
            name=scene.name, vartheta=res.vartheta, translation=res.translation,
            theta=vartheta_to_theta_np(res.vartheta, args.dof),
            initial_vartheta=scene.vartheta, cost=res.cost, terms=res.terms,
            initial_cost=res.initial_cost, initial_terms=res.initial_terms,
            history=dict(best=res.history[:, 0], median=res.history[:, 1],
                         mean=res.history[:, 2]),
            failed_rollouts=res.failed, resets=res.resets, object_position=res.object_pos,
            object_quaternion_wxyz=res.object_quat, contacts=contacts))
    payload = dict(
        format="hoe_train.refine/1", input=str(args.input), backend=backend_name,
        links=args.links,
        seconds=elapsed, scenes_per_second=len(scenes) / elapsed,
        workers=[dict(worker=j.worker, device=j.spec.label, threads=j.spec.threads,
                      scenes=len(j.indices), first_index=j.indices[0], seconds=sec)
                 for j, (_, sec) in zip(jobs, parts, strict=True)],
        sampler=dataclasses.asdict(sampler_cfg),
        cost=dataclasses.asdict(cost_cfg), physics=dataclasses.asdict(physics),
        frame="scene frame: camera axes (+y down), palm centre at the origin, metres, radians",
        skipped=skipped, scenes=out_scenes)
    write_results(args.out, payload)

    table = Table(title=f"hoe-refine: {len(scenes)} scenes in {elapsed:.1f} s "
                        f"({backend_name}, {len(jobs)} worker{'s' if len(jobs) > 1 else ''}), "
                        f"{len(skipped)} skipped")
    for col in ("scene", "cost before", "cost after", "contacts", "failed rollouts"):
        table.add_column(col, justify="right")
    for s in out_scenes[:20]:
        table.add_row(s["name"], f"{s['initial_cost']:.3f}", f"{s['cost']:.3f}",
                      str(len(s["contacts"])), str(s["failed_rollouts"]))
    if len(out_scenes) > 20:
        table.add_row("...", "", "", "", "")
    console.print(table)
    for line in skipped[:10]:
        console.print(f"skipped {line}", markup=False, soft_wrap=True)
    for s in out_scenes:
        if not s["cost"] < float("inf"):
            console.print(f"warning: scene {s['name']!r}: every rollout failed (cost "
                          f"{s['cost']}), its result is the unrefined estimate", markup=False,
                          soft_wrap=True)
    console.print(f"wrote {args.out}", markup=False, soft_wrap=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
