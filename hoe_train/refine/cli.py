"""``hoe-refine``: stability-driven refinement of estimated hand-object states (paper Sec. 3.2).

    hoe-refine INPUT --out RESULTS.json [--backend auto|mujoco|warp] [--device cpu|cuda]
               [--iterations 30] [--samples 300] [--steps 120] [--dof 20|45] [--seed 0]
               [--objective stability|displacement] [--cost held|paper] [--without TERM ...]
               [--object mesh|ellipsoid] [--links ellipsoid|mesh] [--batch-scenes 64]
               [--limit N] [--threads T] [--workers N|auto] [--devices cuda:0,cuda:1|all]
               [--contact-records RECORDS.npz]

INPUT is a JSON file of states or a canonical-format dataset folder (see ``refine/io.py``).
The output JSON holds, per scene, the refined pose (vartheta, root translation, theta), the cost
and each of its terms before and after, the per-iteration history, the contact points and forces
of the refined state (those of its rollout's last step: link, object part, position, normal,
force, distance), and the run's settings; ``--contact-records`` also writes every step's
contacts of each refined state's rollout (``refine.io.write_contact_records``). Scenes are
refined in batches of ``--batch-scenes`` (all their samples in one backend launch). The files
are written atomically at the end; an interrupted run (Ctrl-C) or a failed one writes nothing
(a file already at --out is left as it was).

Bad input refuses the whole run before anything is simulated: every scene is built and checked
first (shapes, finite values, and every radius, mass and friction and the object's distance
within the physical bounds ``config.BOUNDS``), and each bad scene is listed by name and index
(exit code 2). A scene whose every rollout failed (cost inf; the result is its estimate) is
named in a warning.

The run is :func:`~hoe_train.refine.service.refine_states`, as in ``eval.py`` and ``hoe-infer
--refine``. Several workers (``refine/workers.py``): ``--workers N`` spawns N processes, each
refining a contiguous share of the scenes with the same settings and seed; the results are
merged back into input order. Each scene draws from its own random stream (keyed by the seed and
its input index), so a scene's result does not depend on ``--workers`` or ``--batch-scenes``.
With ``--backend warp`` on CUDA, ``--workers auto`` (or ``--devices all``) runs one process per
visible GPU, each pinned to its card by CUDA_VISIBLE_DEVICES, and ``--devices cuda:0,cuda:2``
picks the cards; with MuJoCo C, N processes share the cores (``--threads`` each, default cores /
N; ``auto``: one process on all cores). A worker's error fails the whole run with its message
(exit code 1).

``--backend auto`` (the default) is mujoco-warp on CUDA where a GPU is visible, else MuJoCo C.
``--links mesh`` is the paper's Table 3 ablation "w/o Ellipsoids": the hand links collide with
the convex hulls of mesh segments (a JSON scene's ``link_points``, else the smoothed
ellipsoid-hand mesh split by link, see ``link_meshes.py``) instead of their ellipsoids.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections.abc import Callable

__all__ = ["main", "build_parser"]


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
    from ..cli_args import HelpFormatter
    from ..physics.backend import AUTO, backend_names
    from ..physics.config import BOUNDS, LINK_MODES
    from ..physics.decompose import OBJECT_MODES
    from .config import COST_FORMS, TERMS, RefineConfig, parse_devices, parse_workers

    b, d = BOUNDS, RefineConfig()
    ap = argparse.ArgumentParser(
        prog="hoe-refine", description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
        epilog="Every scene is checked before anything is simulated; one outside these bounds "
               f"refuses the run (exit 2), naming it: hand link radii {b.hand_radius} m, object "
               f"radii / half-extents {b.object_radius} m, object mass {b.object_mass} kg, "
               f"friction {b.friction}, object within {b.object_distance} m of the palm.")
    ap.add_argument("input", help="a JSON file of states or a canonical-format dataset folder")
    ap.add_argument("--out", required=True, help="the results JSON to write")
    ap.add_argument("--backend", choices=(*backend_names(), AUTO), default=d.backend,
                    help="mujoco: MuJoCo C on CPU threads; warp: mujoco-warp (CPU or CUDA); "
                         "auto: warp on CUDA where a GPU is visible, else mujoco")
    ap.add_argument("--device", default=d.device, help="for --backend warp: cpu or cuda")
    ap.add_argument("--threads", type=int, default=d.threads,
                    help="MuJoCo C threads per worker (default: the cores divided among the "
                         "workers)")
    ap.add_argument("--workers", type=_flag(parse_workers), default=d.workers, metavar="N|auto",
                    help="worker processes (default 1, or one per --devices entry); auto: one "
                         "per visible GPU with --backend warp on CUDA, else 1")
    ap.add_argument("--devices", type=_flag(parse_devices), default=d.devices,
                    metavar="cuda:0,cuda:1|all",
                    help="for --backend warp: the GPUs to spread the scenes over, one worker "
                         "process each (all: every visible GPU)")
    ap.add_argument("--iterations", type=int, default=d.iterations, help="sampler iterations K")
    ap.add_argument("--samples", type=int, default=d.samples, help="samples per iteration N")
    ap.add_argument("--steps", type=int, default=d.steps, help="simulated steps per sample T")
    ap.add_argument("--dof", type=int, choices=(20, 45), default=d.dof, help="hinge DoFs")
    ap.add_argument("--seed", type=int, default=d.seed, help="seed of every random draw")
    ap.add_argument("--stop-patience", type=int, default=d.stop_patience, metavar="P",
                    help="convergence stop (off by default): end once no scene's best cost "
                         "fell by more than --stop-tolerance over the last P iterations")
    ap.add_argument("--stop-tolerance", type=float, default=d.stop_tolerance,
                    help="relative fall of the best cost that counts as progress")
    ap.add_argument("--objective", choices=("stability", "displacement"), default=d.objective,
                    help="the sampler's cost: C of Eqs. 5-6, or the object's displacement")
    ap.add_argument("--cost", choices=COST_FORMS, default=d.cost,
                    help="the cost's form: held (every term in units of a tolerance: letting "
                         "the object go never pays, the hand stays near the estimate) or paper "
                         "(Eq. 6 as published)")
    ap.add_argument("--without", nargs="*", default=list(d.without), choices=TERMS,
                    metavar="TERM",
                    help=f"cost terms to switch off (ablations): {', '.join(TERMS)}")
    ap.add_argument("--hand-scale", type=float, default=d.hand_scale, metavar="METRES",
                    help="held cost: the trust region's scale, the estimate's uncertainty "
                         "(the hand terms are the keypoints' mean squared displacement over "
                         "its square)")
    ap.add_argument("--penetration-scale", type=float, default=d.penetration_scale,
                    metavar="METRES",
                    help="held cost: the deepest hand-object interpenetration that costs 1 "
                         "(the term is its square)")
    ap.add_argument("--object", choices=OBJECT_MODES, default=d.object, dest="object_mode",
                    help="collide with the object's mesh (mesh: its convex hull if convex, "
                         "else a V-HACD convex decomposition; hull or decompose: always that) "
                         "or its ellipsoid")
    ap.add_argument("--links", choices=LINK_MODES, default=d.links,
                    help="hand links collide with their ellipsoids, or with the convex hulls "
                         "of mesh segments (the paper's 'w/o Ellipsoids' ablation)")
    ap.add_argument("--batch-scenes", type=int, default=d.batch_scenes,
                    help="scenes whose samples share one backend launch")
    ap.add_argument("--limit", type=int, default=None, help="refine the first N scenes only")
    ap.add_argument("--contact-records", default=None, metavar="RECORDS.npz",
                    help="also write the refined states' contacts of every simulated step "
                         "(link, part, position, normal, force, distance per contact)")
    return ap


def _flag_names(exc: Exception) -> str:
    """A settings message ("refine.batch_scenes=0: ...", "devices: ...") in the CLI's flag
    names ("--batch-scenes=0: ...", "--devices: ...")."""
    text = str(exc)
    m = re.match(r"(?:refine\.)?(iterations|samples|steps|dof|seed|objective|cost|without|links|"
                 r"object|backend|device|devices|threads|workers|batch_scenes|hand_scale|"
                 r"penetration_scale)\b(?=[=: ])",
                 text)
    if m is None:
        return text
    return f"--{m.group(1).replace('_', '-')}{text[m.end():]}"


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

    from ..physics.scene import vartheta_to_theta_np
    from .config import RefineConfig
    from .io import InputError, load_scenes, write_contact_records, write_results
    from .service import refine_states
    from .workers import WorkerError, plan_workers

    console = Console(stderr=True)
    try:
        config = RefineConfig(
            iterations=args.iterations, samples=args.samples, steps=args.steps, dof=args.dof,
            seed=args.seed, stop_patience=args.stop_patience,
            stop_tolerance=args.stop_tolerance, objective=args.objective, cost=args.cost,
            without=tuple(args.without), hand_scale=args.hand_scale,
            penetration_scale=args.penetration_scale, links=args.links,
            object=args.object_mode, backend=args.backend,
            device=args.device, threads=args.threads, workers=args.workers,
            devices=args.devices, batch_scenes=args.batch_scenes)
        plan_workers(config.backend, device=config.device, workers=config.workers,
                     devices=config.devices, threads=config.threads)  # before reading input
        scenes, skipped = load_scenes(args.input, dof=config.dof, object_mode=config.object,
                                      limit=args.limit, links=config.links)
    except (InputError, ValueError) as exc:
        print(f"hoe-refine: {_flag_names(exc)}", file=sys.stderr)
        return 2
    if not scenes:
        print(f"hoe-refine: {args.input}: no scene to refine ({len(skipped)} skipped: "
              f"{'; '.join(skipped[:3])})", file=sys.stderr)
        return 2
    physics = config.physics()
    try:
        with Progress(TextColumn("[bold]refine[/bold] {task.description}"), BarColumn(),
                      TextColumn("{task.completed}/{task.total} iterations"),
                      TimeElapsedColumn(), console=console, transient=False) as bar:
            task = bar.add_task(f"{len(scenes)} scenes", total=None)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            report = refine_states(scenes, config, physics=physics, progress=progress,
                                   contact_steps=args.contact_records is not None)
    except ValueError as exc:  # refused before anything was simulated
        print(f"hoe-refine: {args.input}: {exc}; nothing written", file=sys.stderr)
        return 2
    except WorkerError as exc:
        if exc.remote_traceback:
            print(exc.remote_traceback.rstrip(), file=sys.stderr)
        print(f"hoe-refine: {exc}; nothing written", file=sys.stderr)
        return 1
    out_scenes = []
    for scene, item in zip(scenes, report.results, strict=True):
        res = item.result
        out_scenes.append(dict(
            name=scene.name, vartheta=res.vartheta, translation=res.translation,
            theta=vartheta_to_theta_np(res.vartheta, args.dof),
            initial_vartheta=scene.vartheta, cost=res.cost, terms=res.terms,
            initial_cost=res.initial_cost, initial_terms=res.initial_terms,
            history=dict(best=res.history[:, 0], median=res.history[:, 1],
                         mean=res.history[:, 2]),
            held=res.held, initial_held=res.initial_held, failure=res.failure,
            final_contacts=res.contacts, best_iteration=res.best_iteration,
            hand_displacement_mm=res.hand_displacement * 1e3,
            failed_rollouts=res.failed, resets=res.resets, iterations=res.iterations,
            object_position=res.object_pos,
            object_quaternion_wxyz=res.object_quat, contacts=item.contacts))
    payload = dict(
        format="hoe_train.refine/1", input=str(args.input), backend=report.backend,
        links=args.links,
        seconds=report.seconds, scenes_per_second=len(scenes) / report.seconds,
        workers=[dict(worker=w.worker, device=w.label, threads=w.threads, scenes=w.scenes,
                      first_index=w.first_index, seconds=w.seconds) for w in report.workers],
        refine=dataclasses.asdict(config), sampler=dataclasses.asdict(config.sampler()),
        cost=dataclasses.asdict(config.cost_config()), physics=dataclasses.asdict(physics),
        frame="scene frame: camera axes (+y down), palm centre at the origin, metres, radians",
        skipped=skipped, contact_records=args.contact_records, scenes=out_scenes)
    if args.contact_records is not None:  # first: the results file marks a finished run
        write_contact_records(args.contact_records, [s.name for s in scenes],
                              [item.records for item in report.results])
    write_results(args.out, payload)

    table = Table(title=f"hoe-refine: {len(scenes)} scenes in {report.seconds:.1f} s "
                        f"({report.backend}, {len(report.workers)} worker"
                        f"{'s' if len(report.workers) > 1 else ''}), "
                        f"{len(skipped)} skipped")
    for col in ("scene", "held", "cost before", "cost after", "contacts", "hand moved mm",
                "failed rollouts"):
        table.add_column(col, justify="right")
    for s in out_scenes[:20]:
        table.add_row(s["name"], "yes" if s["held"] else "NO", f"{s['initial_cost']:.3f}",
                      f"{s['cost']:.3f}", str(len(s["contacts"])),
                      f"{s['hand_displacement_mm']:.1f}", str(s["failed_rollouts"]))
    if len(out_scenes) > 20:
        table.add_row("...", "", "", "", "")
    console.print(table)
    for line in skipped[:10]:
        console.print(f"skipped {line}", markup=False, soft_wrap=True)
    n_held = sum(s["held"] for s in out_scenes)
    console.print(f"{n_held} of {len(out_scenes)} refined grasps hold their object",
                  markup=False)
    for s in out_scenes:
        if s["cost"] < float("inf") and not s["held"]:
            console.print(f"warning: scene {s['name']!r}: {s['failure']}", markup=False,
                          soft_wrap=True)
        if not s["cost"] < float("inf"):
            console.print(f"warning: scene {s['name']!r}: every rollout failed (cost "
                          f"{s['cost']}), its result is the unrefined estimate", markup=False,
                          soft_wrap=True)
    for path in (args.contact_records, args.out):
        if path is not None:
            console.print(f"wrote {path}", markup=False, soft_wrap=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
