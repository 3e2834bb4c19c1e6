"""Benchmark (issue 20): does the refinement return a held grasp near the estimate?

    python bench/refine_held.py [--scenes 64] [--forms held paper] [--iterations 30]
                                [--samples 300] [--steps 120] [--backend auto] [--device DEV]
                                [--seed 0] [--data-dir DIR] [--out FILE]

The input: ``--scenes`` synthetic ground-truth grasps, a different object in each
(``refine_mixed.mixed_input``), perturbed as issue 20 prescribes: every hinge by N(0, 0.1 rad),
the root translation by 5-10 mm in a random direction (seeded by ``--seed``; the root rotation
is kept). Each cost form of ``--forms`` (``RefineConfig.cost``: "held", this project's default,
and "paper", Eq. 6 as published) refines the perturbed estimates through ``refine_states``.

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
Results: ``--out`` (JSON, written at the end, atomically). CPU smoke test: ``--scenes 2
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
    ap.add_argument("--forms", nargs="+", choices=COST_FORMS, default=list(COST_FORMS),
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
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench" / "refine_held.json",
                    help="the results (JSON)")
    return ap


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
    """Per scene: MPJPE of the keypoints vs the ground truth [mm], Inter. [cm3], Disp. (T=120)
    [mm], SC (Eq. 6 as published) and the held verdict of one rollout at the state itself."""
    from hoe_train.geometry.meshing import ellipsoids_to_mesh
    from hoe_train.hand.mesh import SMOOTHING_PAIRS
    from hoe_train.metrics.contact import intersection_volume
    from hoe_train.metrics.simulation import simulation_displacement, state_stability_cost
    from hoe_train.physics.link_meshes import hand_keypoints, link_ellipsoids

    mpjpe, inter = [], []
    for s, m, g in zip(scenes, meshes, gt, strict=True):
        a = hand_keypoints(s.tree, s.vartheta, s.translation)
        b = hand_keypoints(g.tree, g.vartheta, g.translation)
        mpjpe.append(float(np.linalg.norm(a - b, axis=-1).mean() * 1e3))
        c, r, rot = link_ellipsoids(s.tree, s.vartheta, s.translation)
        hand = ellipsoids_to_mesh(c, r, rot, segments=32, hull_pairs=SMOOTHING_PAIRS)
        inter.append(intersection_volume(hand, m) * 1e6)
    disp = simulation_displacement(scenes)
    sc = state_stability_cost(scenes)
    return dict(mpjpe_mm=mpjpe, inter_cm3=inter, disp_mm=disp.displacement_mm.tolist(),
                sc=np.where(np.isfinite(sc.total), sc.total, np.nan).tolist())


def _mean(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from refine_mixed import mixed_input

    from hoe_train.atomic import atomic_open
    from hoe_train.refine.config import RefineConfig
    from hoe_train.refine.io import load_scenes
    from hoe_train.refine.service import refine_states

    data = args.input or mixed_input(args.data_dir, args.scenes)
    gt, skipped = load_scenes(data, limit=args.scenes)
    if skipped:
        raise SystemExit(f"refine_held: {len(skipped)} scenes skipped: {skipped[:3]}")
    est = perturb(gt, args.seed)
    meshes = _object_meshes(data, gt)
    t0 = time.perf_counter()
    rows = {"gt": state_metrics(gt, meshes, gt), "input": state_metrics(est, meshes, gt)}
    print(f"refine_held: {len(gt)} scenes; metrics of gt and input in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    runs = {}
    for form in args.forms:
        cfg = RefineConfig(iterations=args.iterations, samples=args.samples, steps=args.steps,
                           cost=form, backend=args.backend, device=args.device,
                           contacts=False)
        report = refine_states(est, cfg)
        res = [item.result for item in report.results]
        refined = [dataclasses.replace(s, vartheta=r.vartheta, translation=r.translation)
                   for s, r in zip(est, res, strict=True)]
        m = state_metrics(refined, meshes, gt)
        m.update(held=[bool(r.held) for r in res], initial_held=[bool(r.initial_held) for r in res],
                 contacts=[int(r.contacts) for r in res],
                 hand_displacement_mm=[r.hand_displacement * 1e3 for r in res],
                 best_iteration=[int(r.best_iteration) for r in res],
                 resets=[int(r.resets) for r in res], failure=[r.failure for r in res])
        rows[form] = m
        runs[form] = dict(seconds=report.seconds, backend=report.backend)
        print(f"refine_held: form {form}: {report.seconds:.1f} s on {report.backend}", flush=True)

    inp = rows["input"]
    print(f"\n{'row':<8} {'held':>6} {'0-contact':>9} {'disp. hand':>10} {'MPJPE':>7} "
          f"{'Inter.':>7} {'Disp.':>8} {'SC':>7} {'x Inter.':>8} {'x Disp.':>8} {'x SC':>6}")
    print(f"{'':<8} {'%':>6} {'':>9} {'mm (med)':>10} {'mm':>7} {'cm3':>7} {'mm':>8} {'':>7}")
    summary = {}
    for name, m in rows.items():
        held = m.get("held")
        zero = "" if held is None else str(sum(c == 0 for c in m["contacts"]))
        hd = "" if held is None else f"{np.median(m['hand_displacement_mm']):.1f}"
        ratios = [_mean(inp[k]) / _mean(m[k]) if _mean(m[k]) > 0 else float("inf")
                  for k in ("inter_cm3", "disp_mm", "sc")]
        s = dict(held=None if held is None else float(np.mean(held)),
                 zero_contact=None if held is None else int(zero),
                 hand_displacement_median_mm=None if held is None else float(hd),
                 mpjpe_mm=_mean(m["mpjpe_mm"]), inter_cm3=_mean(m["inter_cm3"]),
                 disp_mm=_mean(m["disp_mm"]), disp_median_mm=float(np.nanmedian(m["disp_mm"])),
                 sc=_mean(m["sc"]), ratio_inter=ratios[0], ratio_disp=ratios[1],
                 ratio_sc=ratios[2])
        summary[name] = s
        held_txt = "" if held is None else f"{100 * s['held']:.0f}"
        print(f"{name:<8} {held_txt:>6} {zero:>9} {hd:>10} {s['mpjpe_mm']:>7.2f} "
              f"{s['inter_cm3']:>7.2f} {s['disp_mm']:>8.1f} {s['sc']:>7.3f} "
              f"{ratios[0]:>8.2f} {ratios[1]:>8.2f} {ratios[2]:>6.2f}")
    out = dict(date=datetime.date.today().isoformat(), commit=git_commit(),
               argv=sys.argv[1:], scenes=[s.name for s in gt], runs=runs, summary=summary,
               rows=rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"\nrefine_held: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
