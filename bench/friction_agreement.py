"""Contact models of MuJoCo C against PyBullet, the seed paper's engine: held verdicts agreed.

    python bench/friction_agreement.py [--scenes 32] [--perturbations 8] [--steps 120]
        [--candidates elliptic:10:0 elliptic:10:0:0.01:2 ...]

Rollouts: the validation scenes (``physics.validation_scenes``) and ground-truth grasps of the
built-in synthetic data (``data.synthetic.generate_batch``, scenes built as evaluation builds
them: ``evaluation.simulate.scenes_of`` on ``gt_estimates``; drawn now by the current
generator, whose version and schema are printed), each at its own pose and at
``--perturbations`` perturbed ones (every hinge + N(0, ``--hinge-sigma``) rad, the root moved
``--shift`` mm in a random direction; fixed ``--seed``). PyBullet (the "pybullet" backend: its
implicit cone friction, as the paper ran it) gives one verdict per rollout
(``physics.rollout.held`` after T steps), and again from starts nudged by ``--nudge`` (the
verdicts that flips are on its edge); each MuJoCo C contact model of ``--candidates`` (friction
cone, impratio, noslip iterations and, optionally, the contacts' solref: time constant [s] and
damping ratio; PhysicsConfig's fields) gives its own on the same rollouts. Printed per
candidate: the share of verdicts agreeing with PyBullet
(all; validation scenes; synthetic grasps; unperturbed; off the edge; starts at most
``--shallow`` mm inside the object), the disagreements by direction, the validation scenes
whose expected verdict (``ValidationScene.held``) it misses, how far the held validation scenes
moved, how far from PyBullet's the object ends where both hold, and how fast the object
moves before any reset (the median over rollouts of its peak speed: how violently a start's
overlap resolves; PyBullet's is printed above the table); then, for the most
agreeing candidate, agreement by start depth and the scenes where it disagrees most.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import git_commit  # noqa: E402

# Friction models at the default solref, then contact softness (solref) at the default friction.
DEFAULT_CANDIDATES = ("pyramidal:1:0", "elliptic:1:0", "elliptic:10:0", "elliptic:100:0",
                      "elliptic:10:10", "elliptic:10:0:0.01:1", "elliptic:10:0:0.02:1",
                      "elliptic:10:0:0.01:4", "elliptic:10:0:0.02:2")


def _candidate(text: str) -> dict:
    """"cone:impratio:noslip_iterations[:timeconst:dampratio]" -> those PhysicsConfig fields
    (checked by PhysicsConfig; solref left out: its default)."""
    parts = text.split(":")
    if len(parts) not in (3, 5):
        raise argparse.ArgumentTypeError(f"candidate {text!r}: expected cone:impratio:noslip or "
                                         "cone:impratio:noslip:timeconst:dampratio, e.g. "
                                         "elliptic:10:0 or elliptic:10:0:0.01:2")
    try:
        out = dict(cone=parts[0], impratio=float(parts[1]), noslip_iterations=int(parts[2]))
        if len(parts) == 5:
            out["solref"] = (float(parts[3]), float(parts[4]))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"candidate {text!r}: {exc}") from None
    return out


def _args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--scenes", type=int, default=32,
                    help="synthetic ground-truth grasps (0: the validation scenes only)")
    ap.add_argument("--perturbations", type=int, default=8,
                    help="perturbed starts per scene, beside its own pose")
    ap.add_argument("--hinge-sigma", type=float, default=0.1,
                    help="standard deviation [rad] added to every hinge of a perturbed start")
    ap.add_argument("--shift", type=float, nargs=2, default=(5.0, 10.0), metavar=("MIN", "MAX"),
                    help="root translation of a perturbed start [mm], uniform in [MIN, MAX], "
                         "random direction")
    ap.add_argument("--steps", type=int, default=120, help="steps per rollout (T)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the synthetic grasps and of the perturbations")
    ap.add_argument("--candidates", nargs="+", default=list(DEFAULT_CANDIDATES),
                    metavar="CONE:IMPRATIO:NOSLIP[:TIMECONST:DAMPRATIO]",
                    help="MuJoCo C contact models (PhysicsConfig cone, impratio, "
                         "noslip_iterations and optionally solref; solref left out: "
                         "PhysicsConfig's default)")
    ap.add_argument("--nudge", type=float, default=1e-3,
                    help="PyBullet is rerun from starts nudged by this [rad] (hinges; the root "
                         "by 10 mm per rad): verdicts it flips are on the edge (0: off)")
    ap.add_argument("--threads", type=int, default=None,
                    help="MuJoCo C threads; None: all cores")
    ap.add_argument("--no-validation", action="store_true",
                    help="leave the validation scenes out")
    ap.add_argument("--shallow", type=float, default=1.0,
                    help="a start at most this deep [mm] in the object is 'shallow' (a column)")
    ap.add_argument("--list", type=int, default=12,
                    help="name at most this many scenes where the best candidate disagrees")
    args = ap.parse_args(argv)
    if (args.scenes < 0 or args.perturbations < 0 or args.steps < 1 or args.list < 0
            or not args.nudge >= 0 or not args.hinge_sigma >= 0 or not args.shallow >= 0):
        ap.error("--scenes, --perturbations, --list, --nudge, --hinge-sigma and --shallow "
                 "must be >= 0, --steps >= 1")
    try:
        args.candidates = [_candidate(c) for c in args.candidates]
    except argparse.ArgumentTypeError as exc:
        ap.error(f"--candidates: {exc}")
    if not 0 <= args.shift[0] <= args.shift[1]:
        ap.error(f"--shift: expected 0 <= MIN <= MAX, got {args.shift}")
    if args.no_validation and args.scenes == 0:
        ap.error("no scenes: give --scenes N or keep the validation scenes")
    return args


def _scenes(args) -> tuple[list, list[str], list]:
    """(scenes, their group 'validation'/'synthetic', expected verdict or None)."""
    from hoe_train.physics.validation_scenes import validation_scenes

    scenes, group, expected = [], [], []
    if not args.no_validation:
        for vs in validation_scenes().values():
            scenes.append(vs.scene)
            group.append("validation")
            expected.append(vs.held)
    if args.scenes:
        from hoe_train.data.synthetic import SynthConfig, generate_batch
        from hoe_train.evaluation.estimates import gt_estimates
        from hoe_train.evaluation.simulate import scenes_of
        from hoe_train.refine.config import RefineConfig

        samples = generate_batch(args.seed, 0, args.scenes,
                                 SynthConfig(hand_only=0.0, object_only=0.0))
        gt = gt_estimates(samples)
        built, skipped = scenes_of(gt, samples, RefineConfig(), gt=gt, is_gt=True)
        for reason in skipped:
            print(f"# skipped {reason}", file=sys.stderr)
        for s in built:
            if s is not None:
                scenes.append(s)
                group.append("synthetic")
                expected.append(None)
    return scenes, group, expected


def _starts(scenes, args) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per rollout: scene index (R,), vartheta (R, 23), translation (R, 3) [m], perturbed
    (R,) bool; the scene's own pose first, then its perturbations."""
    from hoe_train.physics.scene import clamp_pose

    rng = np.random.default_rng([args.seed, 1])
    idx, v, t, pert = [], [], [], []
    for s, scene in enumerate(scenes):
        for p in range(1 + args.perturbations):
            vt = scene.vartheta.copy()
            tr = scene.translation.copy()
            if p:
                vt[3:] += rng.normal(0.0, args.hinge_sigma, len(vt) - 3)
                vt = clamp_pose(vt[None], scene.dof)[0]
                d = rng.normal(size=3)
                tr = tr + d / np.linalg.norm(d) * rng.uniform(*args.shift) * 1e-3
            idx.append(s)
            v.append(vt)
            t.append(tr)
            pert.append(bool(p))
    return np.array(idx), np.array(v), np.array(t), np.array(pert)


def _verdicts(backend, scenes, idx, v, t, steps) -> dict:
    """Every rollout on ``backend``: held (R,), failed (R,), the final object position (R, 3)
    [m] and its distance from the start (R,) [m], the object's peak speed before its first
    reset (R,) [m/s] (from its positions step to step), and the seconds it took."""
    from hoe_train.physics.rollout import held

    t0 = time.perf_counter()
    start = np.array([scenes[i].obj.position for i in idx])
    r = backend.rollout(scenes, v, t, steps, scene_index=idx)
    end = r.obj_pos[:, -1]
    path = np.concatenate((start[:, None], r.obj_pos), 1)
    speed = np.linalg.norm(np.diff(path, axis=1), axis=-1) / backend.config.timestep
    before = np.cumsum(r.reset, axis=1) == 0  # the steps before the first reset
    speed = np.where(before & np.isfinite(speed), speed, 0.0).max(1)
    return dict(held=held(r, start), failed=r.failed, end=end, speed=speed,
                disp=np.linalg.norm(end - start, axis=-1), s=time.perf_counter() - t0)


def _start_depths(scenes, idx, v, t) -> np.ndarray:
    """(R,) [m]: how deep the hand starts inside the object in each rollout (the deepest of
    MuJoCo's contacts at the start state; 0 where nothing touches)."""
    import mujoco

    from hoe_train.physics.mjcf import scene_mjcf, world_states

    depth = np.zeros(len(idx))
    for s, scene in enumerate(scenes):
        rows = np.flatnonzero(idx == s)
        model = mujoco.MjModel.from_xml_string(scene_mjcf(scene))
        data = mujoco.MjData(model)
        ws = world_states(scene, v[rows], t[rows])
        for k, r in enumerate(rows):
            data.qpos[:], data.qvel[:] = ws.qpos[k], 0.0
            data.mocap_pos[:], data.mocap_quat[:] = ws.mocap_pos[k], ws.mocap_quat[k]
            mujoco.mj_forward(model, data)
            if data.ncon:
                depth[r] = max(0.0, -min(float(c.dist) for c in data.contact[:data.ncon]))
    return depth


def _nudged(scenes, v, t, args) -> tuple[np.ndarray, np.ndarray]:
    """The starts nudged, hinges + N(0, --nudge) rad and root + N(0, --nudge x 10 mm/rad):
    the verdicts such a nudge flips are on the edge (all scenes share one DoF form)."""
    from hoe_train.physics.scene import clamp_pose

    rng = np.random.default_rng([args.seed, 2])
    vn = v.copy()
    vn[:, 3:] += rng.normal(0.0, args.nudge, vn[:, 3:].shape)
    return clamp_pose(vn, scenes[0].dof), t + rng.normal(0.0, args.nudge * 1e-2, t.shape)


def _name(cfg) -> str:
    """A contact model as its table row names it: cone, impratio, noslip, solref."""
    return (f"{cfg.cone}, {cfg.impratio:g}, {cfg.noslip_iterations}, "
            f"({cfg.solref[0]:g}, {cfg.solref[1]:g})")


def main(argv=None) -> None:
    args = _args(argv)
    from hoe_train.physics.backend import make_backend
    from hoe_train.physics.config import PhysicsConfig

    cands = [PhysicsConfig(**c) for c in args.candidates]  # a bad one fails here, named
    t0 = time.perf_counter()
    scenes, group, expected = _scenes(args)
    idx, v, t, pert = _starts(scenes, args)
    grp = np.array([group[i] for i in idx])
    own = ~pert
    val = own & (grp == "validation")
    exp = np.array([bool(expected[i]) for i in idx])  # meaningful on ``val`` rows only
    creep_rows = val & exp  # the validation scenes meant to be held, at their own pose
    depth = _start_depths(scenes, idx, v, t)
    shallow = depth <= args.shallow * 1e-3
    if args.scenes:
        from hoe_train.data.schema import SCHEMA_VERSION
        from hoe_train.data.synthetic import GENERATOR_VERSION
        source = (f"; synthetic grasps drawn now by generator {GENERATOR_VERSION} "
                  f"(schema {SCHEMA_VERSION}), seed {args.seed}")
    else:
        source = ""
    print(f"# friction agreement, commit {git_commit()}{source}: {len(scenes)} scenes "
          f"({group.count('validation')} validation, {group.count('synthetic')} synthetic), "
          f"{len(idx)} rollouts of {args.steps} steps ({args.perturbations} perturbed per "
          f"scene: hinges + N(0, {args.hinge_sigma:g}) rad, root {args.shift[0]:g}-"
          f"{args.shift[1]:g} mm), seed {args.seed}; scenes built in "
          f"{time.perf_counter() - t0:.0f} s; {int(shallow.sum())} start at most "
          f"{args.shallow:g} mm inside the object (median start depth "
          f"{np.median(depth) * 1e3:.2f} mm)")

    ref = make_backend("pybullet", PhysicsConfig())
    pb = _verdicts(ref, scenes, idx, v, t, args.steps)
    edge = np.zeros(len(idx), dtype=bool)
    if args.nudge > 0:
        vn, tn = _nudged(scenes, v, t, args)
        pb_n = _verdicts(ref, scenes, idx, vn, tn, args.steps)
        edge = pb_n["held"] != pb["held"]
    ref.close()
    line = (f"# PyBullet (implicit cone friction): {pb['held'].mean():.1%} held, "
            f"{int(pb['failed'].sum())} failed, median peak speed "
            f"{np.median(pb['speed']):.2f} m/s, {pb['s']:.0f} s")
    if val.any():
        line += (f"; validation scenes as expected: {int((pb['held'] == exp)[val].sum())}/"
                 f"{int(val.sum())}, the held ones moved at most "
                 f"{pb['disp'][creep_rows].max() * 1e3:.2f} mm")
    print(line)
    if args.nudge > 0:
        print(f"# PyBullet against itself nudged ({args.nudge:g} rad, {args.nudge * 10:g} mm): "
              f"{1 - edge.mean():.1%} of verdicts agree; {int(edge.sum())} on the edge")
    print()
    print("| MuJoCo C contact (cone, impratio, noslip, solref) | agree | validation | synthetic | "
          f"unperturbed | off the edge | start <= {args.shallow:g} mm deep | MuJoCo drops, "
          "PyBullet holds | MuJoCo holds, PyBullet drops | held | failed | validation missed | "
          "held validation moved [mm] | both hold: median distance to PyBullet [mm] | "
          "median peak speed [m/s] | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    bins = (0.0, 0.5e-3, 2e-3, 5e-3, np.inf)
    results, by_depth = [], []
    for cfg in cands:
        mj = make_backend("mujoco", cfg, threads=args.threads)
        m = _verdicts(mj, scenes, idx, v, t, args.steps)
        mj.close()
        h = m["held"]
        agree = h == pb["held"]
        missed = [scenes[idx[r]].name for r in np.flatnonzero(val) if h[r] != exp[r]]
        both = h & pb["held"]
        gap = (f"{np.median(np.linalg.norm(m['end'] - pb['end'], axis=-1)[both]) * 1e3:.2f}"
               if both.any() else "-")
        creep = f"{m['disp'][creep_rows].max() * 1e3:.2f}" if creep_rows.any() else "-"

        def share(mask, agree=agree):
            return (f"{agree[mask].mean():.1%} ({int(agree[mask].sum())}/{int(mask.sum())})"
                    if mask.any() else "-")

        print(f"| {_name(cfg)} | "
              f"{share(np.ones_like(agree))} | {share(grp == 'validation')} | "
              f"{share(grp == 'synthetic')} | {share(own)} | {share(~edge)} | "
              f"{share(shallow)} | "
              f"{int((~h & pb['held']).sum())} | {int((h & ~pb['held']).sum())} | "
              f"{h.mean():.1%} | {int(m['failed'].sum())} | {', '.join(missed) or 'none'} | "
              f"{creep} | {gap} | {np.median(m['speed']):.2f} | {m['s']:.0f} |")
        results.append(((not missed, agree.mean()), cfg, h))
        by_depth.append(f"#   {_name(cfg)}: " + "; ".join(
            f"{lo * 1e3:g}-{hi * 1e3:g}: {agree[m].mean():.1%} of {int(m.sum())}"
            for lo, hi in zip(bins[:-1], bins[1:], strict=True)
            for m in [(depth >= lo) & (depth < hi)] if m.any()))
    print()
    print("# agreement by start depth [mm]:")
    print("\n".join(by_depth))
    _, cfg, h = max(results, key=lambda x: x[0])
    bad = np.flatnonzero(h != pb["held"])
    print(f"# most agreeing (validation intent first): {_name(cfg)}; {len(bad)} disagreements, "
          f"{int(edge[bad].sum())} of them on PyBullet's edge")
    # Scenes with the most disagreeing rollouts.
    per = sorted({int(idx[r]) for r in bad}, key=lambda i: -int((idx[bad] == i).sum()))
    for i in per[:args.list]:
        rows = bad[idx[bad] == i]
        sc = scenes[i]
        mu = sc.obj.friction if sc.obj.friction is not None else cfg.friction
        among = ", own pose among them" if own[rows].any() else ""
        print(f"#   {sc.name} ({sc.obj.name}, {sc.obj.mass * 1e3:.1f} g, friction {mu:.3g}): "
              f"{len(rows)}/{int((idx == i).sum())} disagree ({int((~h[rows]).sum())} MuJoCo "
              f"drops, {int(h[rows].sum())} MuJoCo holds{among}); start depth "
              f"{np.median(depth[rows]) * 1e3:.1f} mm (median)")
    print(f"# total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
