"""Benchmark (issue 20): does the refinement return a held grasp near the estimate?

    python bench/refine_held.py [--scenes 64] [--forms held paper] [--iterations 30]
                                [--samples 300] [--steps 120] [--backend auto] [--device DEV]
                                [--seed 0] [--data-dir DIR] [--input FILE] [--out FILE]
                                [--variant NAME=KEY:VALUE,...] [--metrics-later]
    python bench/refine_held.py --rescore FILE [--input FILE] [--out FILE]

The input: ``--scenes`` synthetic ground-truth grasps, a different object in each
(``refine_mixed.mixed_input``), perturbed as issue 20 prescribes: every hinge by N(0, 0.1 rad),
the root translation by 5-10 mm in a random direction (seeded by ``--seed``; the root rotation
is kept). Each cost form of ``--forms`` (``RefineConfig.cost``: "held", this project's default,
and "paper", Eq. 6 as published) refines the perturbed estimates through ``refine_states``;
each ``--variant NAME=KEY:VALUE,...`` adds a row NAME refined with those ``RefineConfig`` fields
changed (e.g. ``pen1=penetration_scale:0.001,hand_scale:0.007``), so that one call on a device
compares settings on the same input.

Per form it prints, against the perturbed input (and the ground truth, for reference):
- held: the share of refined states whose rollout held the object (``RefineResult.held``);
- zero-contact: refined states without a hand-object contact at the last step;
- hand displacement: the median over scenes of the largest keypoint displacement from the
  estimate [mm] (``RefineResult.hand_displacement``);
- MPJPE vs GT: the mean distance of the 21 hand keypoints (``link_meshes.hand_keypoints``, the
  joints of the ellipsoid hand) from the ground truth's [mm], mean over scenes;
- Inter. [cm3]: the exact intersection volume of the smoothed ellipsoid hand mesh and the
  object's mesh (``metrics.contact``); Disp. (T=120) [mm]: ``simulation_displacement``; SC:
  the stability cost of Eq. 6 as published (``state_stability_cost``), all on MuJoCo C;
- the ratios input / refined of Inter. (target 2), Disp. (4) and SC (5), of the means.

Targets (issue 20, at paper settings K = 30, N = 300, T = 120): held >= 90 %, no zero-contact
state, median hand displacement <= 10 mm, MPJPE no worse than the input's, the ratios above.
Results: ``--out`` (JSON, written at the end, atomically). A backend other than MuJoCo C first
runs an untimed warm-up (1 iteration of 8 samples of 10 steps), so that no form's time holds
Warp's kernel compile. ``--metrics-later`` stores the refined states without their metrics
(Inter., Disp., SC, Hasson cost minutes of CPU per row): ``--rescore`` on another machine adds
every missing metric. CPU smoke test: ``--scenes 2
--iterations 1 --samples 8 --steps 20``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import git_commit  # noqa: E402

PERTURB_HINGE = 0.1  # rad, std of every hinge's perturbation
PERTURB_ROOT = (0.005, 0.01)  # m, the root translation's offset range


def _parser() -> argparse.ArgumentParser:
    from hoe_train.refine.config import COST_FORMS, RefineConfig

    d = RefineConfig()
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--scenes", type=int, default=64, help="scenes (distinct objects)")
    ap.add_argument("--forms", nargs="*", choices=COST_FORMS, default=list(COST_FORMS),
                    help="cost forms to refine with")
    ap.add_argument("--iterations", type=int, default=d.iterations, help="sampler K")
    ap.add_argument("--samples", type=int, default=d.samples, help="sampler N")
    ap.add_argument("--steps", type=int, default=d.steps, help="steps T per rollout")
    ap.add_argument("--backend", default=d.backend, help="refinement backend (registry name)")
    ap.add_argument("--device", default=d.device, help="the backend's device (warp)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the perturbation")
    ap.add_argument("--data-dir", type=Path, default=ROOT / ".cache" / "bench",
                    help="cache of the synthetic input")
    ap.add_argument("--input", type=Path, default=None,
                    help="a hoe-refine JSON input made by refine_mixed.mixed_input (default: "
                         "made, or found, in --data-dir)")
    ap.add_argument("--rescore", type=Path, default=None, metavar="FILE",
                    help="add Disp. (Hasson) to a results file of a machine without pybullet "
                         "(same --input / --data-dir), then print and write --out")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench" / "refine_held.json",
                    help="the results (JSON)")
    ap.add_argument("--variant", action="append", default=[], type=_variant,
                    metavar="NAME=KEY:VALUE,...",
                    help="one more row: the held form with these RefineConfig fields changed")
    ap.add_argument("--metrics-later", action="store_true",
                    help="store the refined states only; --rescore adds their metrics")
    return ap


def _variant(text: str) -> tuple[str, dict]:
    """``NAME=KEY:VALUE,...`` -> (NAME, {KEY: VALUE}), VALUE an int, float or string, KEY a
    field of RefineConfig (checked when the row runs)."""
    from hoe_train.refine.config import RefineConfig

    name, sep, rest = text.partition("=")
    if not sep or not name.isidentifier() or not rest:
        raise argparse.ArgumentTypeError(f"--variant {text!r}: expected NAME=KEY:VALUE,...")
    fields = {f.name for f in dataclasses.fields(RefineConfig)}
    out = {}
    for item in rest.split(","):
        key, sep, value = item.partition(":")
        if not sep or key not in fields:
            raise argparse.ArgumentTypeError(
                f"--variant {text!r}: {item!r} is not KEY:VALUE with KEY a RefineConfig field")
        for cast in (int, float):
            try:
                value = cast(value)
                break
            except ValueError:
                pass
        out[key] = value
    return name, out


def perturb(scenes: list, seed: int) -> list:
    """The scenes with every hinge moved by N(0, PERTURB_HINGE) (clipped to the limits) and the
    root translation by PERTURB_ROOT [m] in a uniformly random direction."""
    from hoe_train.physics.scene import clamp_pose

    rng = np.random.default_rng(seed)
    out = []
    for s in scenes:
        v = s.vartheta.copy()
        v[3:] += PERTURB_HINGE * rng.standard_normal(len(v) - 3)
        d = rng.standard_normal(3)
        t = s.translation + rng.uniform(*PERTURB_ROOT) * d / np.linalg.norm(d)
        out.append(dataclasses.replace(s, vartheta=clamp_pose(v[None], s.dof)[0],
                                       translation=t))
    return out


def _object_meshes(data: Path, scenes: list) -> list:
    """Each scene's object mesh [m] posed in the scene frame (palm at the origin)."""
    from hoe_train.refine.io import load_object_mesh

    rows = json.loads(data.read_text())["scenes"][:len(scenes)]
    meshes = []
    for row, s in zip(rows, scenes, strict=True):
        m = load_object_mesh(row["object"]["mesh"], s.name).copy()
        m.apply_transform(_pose(s.obj.rotation, s.obj.position))
        meshes.append(m)
    return meshes


def _pose(rot, pos) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    return t


def state_metrics(scenes: list, meshes: list, gt: list) -> dict:
    """Per scene: the state (vartheta, translation), MPJPE of the keypoints vs the ground truth
    [mm], Inter. [cm3], Disp. (T=120) [mm], SC (Eq. 6 as published) and Disp. (Hasson) [mm]
    (:func:`hasson_metric`)."""
    from hoe_train.metrics.contact import intersection_volume
    from hoe_train.metrics.simulation import simulation_displacement, state_stability_cost
    from hoe_train.physics.link_meshes import hand_keypoints

    hands = [_hand_mesh(s) for s in scenes]
    mpjpe, inter = [], []
    for s, m, g, hand in zip(scenes, meshes, gt, hands, strict=True):
        a = hand_keypoints(s.tree, s.vartheta, s.translation)
        b = hand_keypoints(g.tree, g.vartheta, g.translation)
        mpjpe.append(float(np.linalg.norm(a - b, axis=-1).mean() * 1e3))
        inter.append(intersection_volume(hand, m) * 1e6)
    disp = simulation_displacement(scenes)
    sc = state_stability_cost(scenes)
    return dict(vartheta=[s.vartheta.tolist() for s in scenes],
                translation=[s.translation.tolist() for s in scenes], mpjpe_mm=mpjpe,
                inter_cm3=inter, disp_mm=disp.displacement_mm.tolist(),
                sc=np.where(np.isfinite(sc.total), sc.total, np.nan).tolist(),
                disp_hasson_mm=hasson_metric(scenes, meshes, hands))


def _hand_mesh(scene):
    """The scene's ellipsoid hand as its convex-hull-smoothed mesh [m], scene frame: the mesh of
    Inter. and Disp. (Hasson), built once per state."""
    from hoe_train.geometry.meshing import ellipsoids_to_mesh
    from hoe_train.hand.mesh import SMOOTHING_PAIRS
    from hoe_train.physics.link_meshes import link_ellipsoids

    c, r, rot = link_ellipsoids(scene.tree, scene.vartheta, scene.translation)
    return ellipsoids_to_mesh(c, r, rot, segments=32, hull_pairs=SMOOTHING_PAIRS)


def hasson_metric(scenes: list, meshes: list, hands: list | None = None) -> list:
    """Disp. (Hasson) [mm] of each state (``metrics.hasson``: PyBullet, the ``hasson`` extra),
    on the smoothed hand mesh and the object mesh of Inter.; NaN for all where pybullet is
    missing (the GPU machine's packages lack it: ``--rescore`` adds it afterwards)."""
    from hoe_train.metrics.hasson import hasson_displacement, require_pybullet

    try:
        require_pybullet()
    except ImportError as exc:
        print(f"refine_held: no Disp. (Hasson): {exc}", flush=True)
        return [float("nan")] * len(scenes)
    hands = [_hand_mesh(s) for s in scenes] if hands is None else hands
    out = []
    for hand, m in zip(hands, meshes, strict=True):
        out.append(1e3 * hasson_displacement(hand.vertices, hand.faces, m.vertices, m.faces))
    return out


def _mean(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


def _summary(rows: dict) -> dict:
    """Per row the figures of the module docstring, and the input / row ratios of the means."""
    inp = rows["input"]
    summary = {}
    for name, m in rows.items():
        s = dict(mpjpe_mm=_mean(m["mpjpe_mm"]), inter_cm3=_mean(m["inter_cm3"]),
                 disp_mm=_mean(m["disp_mm"]), disp_median_mm=_median(m["disp_mm"]),
                 disp_hasson_mm=_mean(m["disp_hasson_mm"]), sc=_mean(m["sc"]))
        for k in ("inter_cm3", "disp_mm", "disp_hasson_mm", "sc"):
            s[f"ratio_{k}"] = _mean(inp[k]) / s[k] if s[k] > 0 else float("nan")
        if "held" in m:
            s.update(held=float(np.mean(m["held"])),
                     zero_contact=int(sum(c == 0 for c in m["contacts"])),
                     hand_displacement_median_mm=_median(m["hand_displacement_mm"]),
                     best_iteration_median=_median(m["best_iteration"]))
        summary[name] = s
    return summary


def _median(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.nanmedian(x)) if np.isfinite(x).any() else float("nan")


def _print(summary: dict) -> None:
    print(f"\n{'row':<7} {'held':>5} {'0-cnt':>5} {'hand':>6} {'MPJPE':>6} {'Inter.':>6} "
          f"{'Disp.':>7} {'Disp.H':>6} {'SC':>6} | {'x Int':>5} {'x Disp':>6} {'x D.H':>5} "
          f"{'x SC':>5}")
    print(f"{'':<7} {'%':>5} {'':>5} {'mm med':>6} {'mm':>6} {'cm3':>6} {'mm':>7} {'mm':>6}")
    for name, s in summary.items():
        held = f"{100 * s['held']:.0f}" if "held" in s else ""
        zero = str(s.get("zero_contact", ""))
        hand = f"{s['hand_displacement_median_mm']:.1f}" if "held" in s else ""
        print(f"{name:<7} {held:>5} {zero:>5} {hand:>6} {s['mpjpe_mm']:>6.2f} "
              f"{s['inter_cm3']:>6.2f} {s['disp_mm']:>7.1f} {s['disp_hasson_mm']:>6.1f} "
              f"{s['sc']:>6.3f} | {s['ratio_inter_cm3']:>5.2f} {s['ratio_disp_mm']:>6.2f} "
              f"{s['ratio_disp_hasson_mm']:>5.2f} {s['ratio_sc']:>5.2f}")


def _write(out: dict, path: Path) -> None:
    from hoe_train.atomic import atomic_open

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"\nrefine_held: wrote {path}")


def _load(args) -> tuple[Path, list, list]:
    from refine_mixed import mixed_input

    from hoe_train.refine.io import load_scenes

    data = args.input or mixed_input(args.data_dir, args.scenes)
    gt, skipped = load_scenes(data, limit=args.scenes)
    if skipped:
        raise SystemExit(f"refine_held: {len(skipped)} scenes skipped: {skipped[:3]}")
    return data, gt, _object_meshes(data, gt)


def rescore(args) -> int:
    """``--rescore FILE``: add the missing metrics to a results file (its states are stored):
    all of them for rows made with ``--metrics-later``, Disp. (Hasson) where pybullet was
    missing; print the table and write ``--out``."""
    out = json.loads(args.rescore.read_text())
    args.scenes = len(out["scenes"])
    _, gt, meshes = _load(args)
    est = perturb(gt, out.get("seed", args.seed))
    for name, m in out["rows"].items():
        if "vartheta" not in m:  # gt and input of a --metrics-later run
            m.update(state_metrics(gt if name == "gt" else est, meshes, gt))
            continue
        scenes = [dataclasses.replace(s, vartheta=np.asarray(v), translation=np.asarray(t))
                  for s, v, t in zip(gt, m["vartheta"], m["translation"], strict=True)]
        if "mpjpe_mm" not in m:
            m.update(state_metrics(scenes, meshes, gt))
        elif not np.isfinite(np.asarray(m["disp_hasson_mm"], dtype=float)).any():
            m["disp_hasson_mm"] = hasson_metric(scenes, meshes)
    out["summary"] = _summary(out["rows"])
    out["rescored"] = dict(date=datetime.date.today().isoformat(), commit=git_commit())
    _print(out["summary"])
    _write(out, args.out)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.rescore is not None:
        return rescore(args)
    from hoe_train.refine.config import RefineConfig
    from hoe_train.refine.service import refine_states

    data, gt, meshes = _load(args)
    est = perturb(gt, args.seed)
    t0 = time.perf_counter()
    if args.metrics_later:
        rows = {"gt": {}, "input": {}}
    else:
        rows = {"gt": state_metrics(gt, meshes, gt), "input": state_metrics(est, meshes, gt)}
    print(f"refine_held: {len(gt)} scenes; metrics of gt and input in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    if args.backend != "mujoco":  # Warp compiles its kernels on first use (50-100 s cold)
        t0 = time.perf_counter()
        refine_states(est, RefineConfig(iterations=1, samples=8, steps=10, backend=args.backend,
                                        device=args.device, contacts=False))
        print(f"refine_held: untimed warm-up in {time.perf_counter() - t0:.1f} s", flush=True)
    runs = {}
    for form, changed in [(f, {"cost": f}) for f in args.forms] + args.variant:
        if form in rows:
            raise SystemExit(f"refine_held: row {form!r} given twice")
        settings = dict(iterations=args.iterations, samples=args.samples, steps=args.steps,
                        backend=args.backend, device=args.device, contacts=False)
        cfg = RefineConfig(**{**settings, **changed})
        report = refine_states(est, cfg)
        res = [item.result for item in report.results]
        refined = [dataclasses.replace(s, vartheta=r.vartheta, translation=r.translation)
                   for s, r in zip(est, res, strict=True)]
        if args.metrics_later:
            m = dict(vartheta=[s.vartheta.tolist() for s in refined],
                     translation=[s.translation.tolist() for s in refined])
        else:
            m = state_metrics(refined, meshes, gt)
        m.update(held=[bool(r.held) for r in res], initial_held=[bool(r.initial_held) for r in res],
                 contacts=[int(r.contacts) for r in res],
                 hand_displacement_mm=[r.hand_displacement * 1e3 for r in res],
                 best_iteration=[int(r.best_iteration) for r in res],
                 resets=[int(r.resets) for r in res], failure=[r.failure for r in res])
        rows[form] = m
        runs[form] = dict(seconds=report.seconds, backend=report.backend, settings=changed)
        print(f"refine_held: row {form} ({changed}): {report.seconds:.1f} s on "
              f"{report.backend}; held {np.mean(m['held']):.0%}, hand moved "
              f"{_median(m['hand_displacement_mm']):.1f} mm (median)", flush=True)
        # Each row as it ends: a call cut off by its time limit keeps the rows it finished.
        _write(dict(date=datetime.date.today().isoformat(), commit=git_commit(),
                    argv=sys.argv[1:], input=str(data), seed=args.seed,
                    scenes=[s.name for s in gt], runs=runs, rows=rows), args.out)
    if args.metrics_later:
        return 0
    summary = _summary(rows)
    _print(summary)
    _write(dict(date=datetime.date.today().isoformat(), commit=git_commit(),
                argv=sys.argv[1:], input=str(data), seed=args.seed, scenes=[s.name for s in gt],
                runs=runs, summary=summary, rows=rows), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
