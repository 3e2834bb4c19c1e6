"""``hoe-refine``: stability-driven refinement of estimated hand-object states (paper Sec. 3.2).

    hoe-refine INPUT --out RESULTS.json [--backend mujoco|warp] [--device cpu|cuda]
               [--iterations 30] [--samples 300] [--steps 120] [--dof 20|45] [--seed 0]
               [--objective stability|displacement] [--without TERM ...]
               [--object mesh|ellipsoid] [--links ellipsoid|mesh] [--batch-scenes 64]
               [--limit N] [--threads T]

INPUT is a JSON file of states or a canonical-format dataset folder (see ``refine_io.py``).
The output JSON holds, per scene, the refined pose (vartheta, root translation, theta), the cost
and each of its terms before and after, the per-iteration history, the contact points and forces
of the refined state, and the run's settings. Scenes are refined in batches of
``--batch-scenes`` (all their samples in one backend launch). The file is written atomically at
the end; an interrupted run writes nothing.

``--links mesh`` is the paper's Table 3 ablation "w/o Ellipsoids": the hand links collide with
the convex hulls of mesh segments (a JSON scene's ``link_points``, else the smoothed
ellipsoid-hand mesh split by link, see ``link_meshes.py``) instead of their ellipsoids.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

__all__ = ["main", "build_parser"]

_TERMS = ("object_translation", "object_rotation", "hand_pose", "hand_translation", "force",
          "torque", "contacts")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hoe-refine", description=__doc__.splitlines()[0])
    ap.add_argument("input", help="a JSON file of states or a canonical-format dataset folder")
    ap.add_argument("--out", required=True, help="the results JSON to write")
    ap.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco",
                    help="mujoco: MuJoCo C on CPU threads; warp: mujoco-warp (CPU or CUDA)")
    ap.add_argument("--device", default=None, help="for --backend warp: cpu or cuda")
    ap.add_argument("--threads", type=int, default=None, help="MuJoCo C threads (all cores)")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--dof", type=int, choices=(20, 45), default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--objective", choices=("stability", "displacement"), default="stability")
    ap.add_argument("--without", nargs="*", default=[], choices=_TERMS, metavar="TERM",
                    help=f"cost terms to switch off (ablations): {', '.join(_TERMS)}")
    ap.add_argument("--object", choices=("mesh", "ellipsoid"), default="mesh", dest="object_mode",
                    help="collide with the object's mesh (convex hull) or its ellipsoid")
    ap.add_argument("--links", choices=("ellipsoid", "mesh"), default="ellipsoid",
                    help="hand links collide with their ellipsoids, or with the convex hulls "
                         "of mesh segments (the paper's 'w/o Ellipsoids' ablation)")
    ap.add_argument("--batch-scenes", type=int, default=64)
    ap.add_argument("--limit", type=int, default=None, help="refine the first N scenes only")
    return ap


def _backend(args, physics):
    if args.backend == "mujoco":
        from .backend_mujoco import MujocoBackend

        return MujocoBackend(physics, threads=args.threads)
    from .backend_warp import WarpBackend

    return WarpBackend(physics, device=args.device)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from .backend_mujoco import MujocoBackend, contact_points
    from .config import CostConfig, PhysicsConfig, SamplerConfig
    from .refine_io import InputError, load_scenes, write_results
    from .sampler import refine
    from .scene import vartheta_to_theta_np

    console = Console(stderr=True)
    try:
        sampler_cfg = SamplerConfig(iterations=args.iterations, samples=args.samples,
                                    steps=args.steps, dof=args.dof, seed=args.seed)
        cost_cfg = CostConfig(objective=args.objective, **{t: False for t in args.without})
        if args.batch_scenes < 1:
            raise ValueError(f"--batch-scenes must be >= 1, got {args.batch_scenes}")
        scenes, skipped = load_scenes(args.input, dof=args.dof, object_mode=args.object_mode,
                                      limit=args.limit, links=args.links)
    except (InputError, ValueError) as exc:
        print(f"hoe-refine: {exc}", file=sys.stderr)
        return 2
    if not scenes:
        print(f"hoe-refine: {args.input}: no scene to refine ({len(skipped)} skipped: "
              f"{'; '.join(skipped[:3])})", file=sys.stderr)
        return 2
    physics = PhysicsConfig()
    backend = _backend(args, physics)
    # Contacts of the refined states come from MuJoCo C, the reference engine, on one thread.
    reference = backend if isinstance(backend, MujocoBackend) else MujocoBackend(physics,
                                                                                 threads=1)
    results, t0 = [], time.perf_counter()
    batches = [scenes[i:i + args.batch_scenes] for i in range(0, len(scenes), args.batch_scenes)]
    with Progress(TextColumn("[bold]refine[/bold] {task.description}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} iterations"), TimeElapsedColumn(),
                  console=console, transient=False) as bar:
        task = bar.add_task(f"{len(scenes)} scenes", total=len(batches) * args.iterations)
        for batch in batches:
            results += refine(batch, backend, sampler_cfg, cost_cfg,
                              progress=lambda k, best: bar.advance(task))
    elapsed = time.perf_counter() - t0

    out_scenes = []
    for scene, res in zip(scenes, results, strict=True):
        contacts = contact_points(reference, scene, res.vartheta, res.translation, args.steps,
                                  reset_distance=cost_cfg.reset_distance,
                                  reset_angle=cost_cfg.reset_angle)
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
        format="hoe_train.refine/1", input=str(args.input), backend=backend.name,
        links=args.links,
        seconds=elapsed, sampler=dataclasses.asdict(sampler_cfg),
        cost=dataclasses.asdict(cost_cfg), physics=dataclasses.asdict(physics),
        frame="scene frame: camera axes (+y down), palm centre at the origin, metres, radians",
        skipped=skipped, scenes=out_scenes)
    write_results(args.out, payload)

    table = Table(title=f"hoe-refine: {len(scenes)} scenes in {elapsed:.1f} s "
                        f"({backend.name}), {len(skipped)} skipped")
    for col in ("scene", "cost before", "cost after", "contacts", "failed rollouts"):
        table.add_column(col, justify="right")
    for s in out_scenes[:20]:
        table.add_row(s["name"], f"{s['initial_cost']:.3f}", f"{s['cost']:.3f}",
                      str(len(s["contacts"])), str(s["failed_rollouts"]))
    if len(out_scenes) > 20:
        table.add_row("...", "", "", "", "")
    console.print(table)
    for line in skipped[:10]:
        console.print(f"skipped {line}")
    console.print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
