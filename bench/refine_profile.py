"""Profile (issue 19): where one mujoco-warp step of the refinement spends its time.

    python bench/refine_profile.py [--device cuda] [--worlds 300 19200] [--scenes palm_up|mixed]
                                   [--mixed-scenes 64] [--steps 20]
                                   [--solver 50/20 20/10 10/5] [--maxhullvert 0 64 32 16]
                                   [--sweep-worlds W] [--out-dir DIR]

The scene batch: the palm-up validation scene (``physics/validation_scenes.py``) in every world, or
``--scenes mixed``: the first ``--mixed-scenes`` scenes of ``bench/refine_mixed.py``'s input (a
different object each), the worlds split evenly over them. The start states are one sampler
iteration's draws around each scene's estimate (``SamplerConfig``'s spreads). Everything runs
through ``WarpBackend.rollout`` (the refinement's own path: the MJCF, the Model, the record
kernel); the breakdown hooks into mujoco-warp only.

Per world count, two figures:

* ms/step (graph): the wall time of a rollout of 2S steps minus one of S steps (``--steps``;
  each the best of 3), over S, the step loop replayed as a captured graph (CUDA) as the
  refinement runs it: launch overhead and fixed costs (transfers of the start states, the
  readback) cancel out, though the readback of the S extra steps' histories stays in.
* the breakdown, a rollout of S steps without a graph: on CUDA, Warp's per-kernel GPU times
  (``wp.timing_begin(cuda_filter=...)``: kernels, built-in kernels, memsets) summed by phase,
  the phase taken from the Python module that defines the kernel: mujoco_warp's
  ``collision_driver`` (broadphase), the other ``collision_*`` modules (narrowphase),
  ``constraint`` (constraint assembly), ``solver`` (constraint solve), hoe_train (our
  record-and-reset kernel) and the rest (kinematics, smooth dynamics, sensors, integration);
  ``io`` (``reset_data``, once per rollout) is left out. The GPU times of a kernel-by-kernel
  run add no launch gaps, so their sum is below ms/step (graph) when the card idles between
  small kernels. On the CPU (Warp's CPU device runs kernels synchronously), the wall time of
  mujoco-warp's own calls instead: ``nxn_broadphase`` / ``sap_broadphase``, ``_narrowphase``,
  ``constraint.make_constraint``, ``solver.solve``, the rest of ``step``, and what the rollout
  does outside ``step`` (the record kernel, resets, copies). At small world counts these CPU
  times are mostly Warp's per-launch Python overhead, which the graph replay does not pay.

Sweeps at ``--sweep-worlds`` (default: the largest of ``--worlds``), ms/step (graph) and the
solve's share each: the solver caps ``PhysicsConfig.iterations`` / ``ls_iterations``
(``--solver IT/LS ...``; mujoco-warp 3.17 has no ``opt.ls_parallel``: it was removed in 3.9.1),
and the object's convex-hull vertex cap, MuJoCo's ``maxhullvert`` on the object's mesh assets
(``--maxhullvert N ...``; 0 is MuJoCo's default, no cap), set by editing the scene's MJCF.

CPU smoke test: ``--device cpu --worlds 8 --steps 2 --solver 50/20 10/5 --maxhullvert 0 16``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import re
import shlex
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import git_commit  # noqa: E402

PHASES = ("collision: broadphase", "collision: narrowphase", "constraint assembly",
          "constraint solve", "rest of step", "record kernel (ours)")


def _solver(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)/(\d+)", text)
    if not m or int(m[1]) < 1 or int(m[2]) < 1:
        raise argparse.ArgumentTypeError(f"expected ITERATIONS/LS_ITERATIONS (positive), got "
                                         f"{text!r}")
    return int(m[1]), int(m[2])


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="Warp device: cuda, cuda:N or cpu")
    ap.add_argument("--worlds", type=int, nargs="+", default=[300, 19200])
    ap.add_argument("--scenes", choices=("palm_up", "mixed"), default="palm_up")
    ap.add_argument("--mixed-scenes", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20, help="S: steps per timed rollout")
    ap.add_argument("--solver", type=_solver, nargs="*", default=[(50, 20), (20, 10), (10, 5)],
                    metavar="IT/LS", help="solver caps to sweep (the first is the breakdown's)")
    ap.add_argument("--maxhullvert", type=int, nargs="*", default=[0, 64, 32, 16],
                    help="object hull vertex caps to sweep (0: none; else >= 4)")
    ap.add_argument("--sweep-worlds", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-dir", default=None, help="refine_mixed's input cache (--scenes mixed)")
    ap.add_argument("--out-dir", default=None, help="where profile.json goes (default: none)")
    return ap


def _scenes(args):
    if args.scenes == "palm_up":
        from hoe_train.physics.validation_scenes import validation_scenes

        return [validation_scenes()["palm_up"].scene]
    from refine_mixed import mixed_input

    from hoe_train.refine.io import load_scenes

    data_dir = Path(args.data_dir or Path(tempfile.gettempdir()) / "hoe_refine_mixed")
    path = mixed_input(data_dir, args.mixed_scenes)
    return load_scenes(path, limit=args.mixed_scenes)[0]


def _starts(scenes, n_world: int, seed: int):
    """One sampler iteration's draws: (vartheta (W, D), translation (W, 3), scene_index (W,))."""
    from hoe_train.physics.scene import clamp_pose
    from hoe_train.refine.config import SamplerConfig

    cfg = SamplerConfig()
    rng = np.random.default_rng(seed)
    idx = np.arange(n_world) * len(scenes) // n_world
    mean_v = np.stack([s.vartheta for s in scenes])[idx]
    mean_t = np.stack([s.translation for s in scenes])[idx]
    spread_v, spread_t = cfg.initial_spread("paper")  # the spread the profiles were taken at
    v = mean_v + spread_v * rng.standard_normal(mean_v.shape)
    t = mean_t + spread_t * rng.standard_normal(mean_t.shape)
    dof = mean_v.shape[1] - 3
    return clamp_pose(v, dof), t, idx


_OBJECT_MESHES = ("object_part", "union_mesh")  # mjcf.py's object meshes, backend_warp's union


@contextlib.contextmanager
def _hull_cap(cap: int):
    """``maxhullvert="cap"`` on the object mesh assets (the scene's parts and a batched group's
    union meshes) of every MJCF WarpBackend compiles; yields the list of MJCFs capped, so that
    a caller can check the backend did compile through it."""
    capped_calls: list[int] = []
    if not cap:
        yield capped_calls
        return
    import xml.etree.ElementTree as ET

    from hoe_train.physics import backend_warp

    orig = backend_warp.scene_mjcf

    def capped(*a, **k):
        root = ET.fromstring(orig(*a, **k))
        meshes = [m for m in root.iter("mesh") if m.get("name", "").startswith(_OBJECT_MESHES)]
        if not meshes:
            raise SystemExit("refine_profile: the scene MJCF has no object mesh asset "
                             f"({', '.join(_OBJECT_MESHES)}...) to cap: did mjcf.py rename them?")
        for m in meshes:
            m.set("maxhullvert", str(cap))
        capped_calls.append(len(meshes))
        return ET.tostring(root, encoding="unicode")

    backend_warp.scene_mjcf = capped
    try:
        yield capped_calls
    finally:
        backend_warp.scene_mjcf = orig


def _hull_vertices(backend, scenes) -> str:
    """The convex-hull vertex counts MuJoCo builds for the scenes' object meshes: "N" for one
    mesh, else "min-max (sum)"."""
    import mujoco

    from hoe_train.physics import backend_warp

    counts = []
    for scene in scenes:
        mjm = mujoco.MjModel.from_xml_string(backend_warp.scene_mjcf(scene, backend.config))
        for i in range(mjm.nmesh):
            if mujoco.mj_id2name(mjm, mujoco.mjtObj.mjOBJ_MESH, i).startswith(_OBJECT_MESHES):
                adr = int(mjm.mesh_graphadr[i])
                counts.append(int(mjm.mesh_graph[adr]) if adr >= 0 else int(mjm.mesh_vertnum[i]))
    if len(counts) == 1:
        return str(counts[0])
    return f"{min(counts)}-{max(counts)} (sum {sum(counts)})"


def _sync(wp, device):
    wp.synchronize_device(device)


def _ms_per_step(backend, scenes, starts, steps: int, wp, repeats: int = 3) -> float:
    """(wall(2S steps) - wall(S steps)) / S [ms], each the best of ``repeats`` calls after an
    untimed one (build, capture)."""
    v, t, idx = starts
    times = {}
    for s in (steps, 2 * steps):
        backend.rollout(scenes, v, t, s, scene_index=idx)
        best = float("inf")
        for _ in range(repeats):
            _sync(wp, backend.device)
            t0 = time.perf_counter()
            backend.rollout(scenes, v, t, s, scene_index=idx)
            _sync(wp, backend.device)
            best = min(best, time.perf_counter() - t0)
        times[s] = best
    return 1e3 * (times[2 * steps] - times[steps]) / steps


def _kernel_modules(wp) -> dict[str, set[str]]:
    """Kernel key -> the Python modules defining a kernel of that key (every loaded module)."""
    from warp._src import context

    out: dict[str, set[str]] = defaultdict(set)
    for mod in list(context.user_modules.values()):
        for key, k in list(mod.kernels.items()):
            func = getattr(k, "func", None)
            out[key].add(getattr(func, "__module__", None) or mod.name)
    return out


def _phase_of(modules: set[str], key: str) -> str | None:
    """The phase of a kernel from its defining modules (None: outside the step, left out)."""
    mod = sorted(modules)[0] if modules else ""
    short = mod.rsplit(".", 1)[-1]
    if mod.startswith("hoe_train"):
        return "record kernel (ours)"
    if short == "io":
        return None
    if short == "collision_driver":
        return "collision: narrowphase" if "narrow" in key else "collision: broadphase"
    if short.startswith("collision"):
        return "collision: narrowphase"
    if short == "constraint":
        return "constraint assembly"
    if short == "solver":
        return "constraint solve"
    return "rest of step"


def _breakdown_cuda(backend, scenes, starts, steps: int, wp) -> tuple[dict, dict]:
    """(phase -> ms per step, kernel -> ms per step) from Warp's CUDA activity timing."""
    v, t, idx = starts
    backend.rollout(scenes, v, t, steps, scene_index=idx)  # warm: modules loaded
    keys = _kernel_modules(wp)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN | wp.TIMING_MEMSET)
    try:
        backend.rollout(scenes, v, t, steps, scene_index=idx)
    finally:
        results = wp.timing_end()
    phases: dict[str, float] = dict.fromkeys(PHASES, 0.0)
    kernels: dict[str, float] = defaultdict(float)
    for r in results:
        name = r.name
        if r.filter == wp.TIMING_KERNEL:
            key = re.sub(r"^(forward|backward) kernel ", "", name)
            key = re.sub(r"_[0-9a-f]{8}$", "", key)
            mods = keys.get(key, set())
            phase = _phase_of(mods, key)
            label = f"{key} [{','.join(sorted(m.rsplit('.', 1)[-1] for m in mods)) or '?'}]"
        else:  # built-in kernels and memsets: zeroing of mujoco-warp's buffers in the step
            phase, label = "rest of step", name
        if phase is None:
            continue
        phases[phase] += r.elapsed / steps
        kernels[label] += r.elapsed / steps
    return phases, dict(kernels)


def _breakdown_cpu(backend, scenes, starts, steps: int, wp) -> tuple[dict, dict]:
    """(phase -> ms per step, call -> ms per step): wall times of mujoco-warp's calls (Warp's
    CPU device runs each launch to completion before returning)."""
    import mujoco_warp
    from mujoco_warp._src import collision_driver, constraint, solver

    v, t, idx = starts
    backend.rollout(scenes, v, t, steps, scene_index=idx)  # warm
    spent: dict[str, float] = defaultdict(float)
    hooks = [(collision_driver, "nxn_broadphase", "collision: broadphase"),
             (collision_driver, "sap_broadphase", "collision: broadphase"),
             (collision_driver, "_narrowphase", "collision: narrowphase"),
             (constraint, "make_constraint", "constraint assembly"),
             (solver, "solve", "constraint solve"),
             (mujoco_warp, "step", "step"), (mujoco_warp, "reset_data", "reset")]
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in hooks]

    def timed(fn, label):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[label] += time.perf_counter() - t0
        return wrapper

    for (mod, name, label), (_, _, fn) in zip(hooks, saved, strict=True):
        setattr(mod, name, timed(fn, label))
    try:
        t0 = time.perf_counter()
        backend.rollout(scenes, v, t, steps, scene_index=idx)
        total = time.perf_counter() - t0
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)
    ms = {k: 1e3 * x / steps for k, x in spent.items()}
    inner = sum(ms.get(p, 0.0) for p in PHASES[:4])
    phases = {p: ms.get(p, 0.0) for p in PHASES[:4]}
    phases["rest of step"] = ms.get("step", 0.0) - inner
    outside = 1e3 * total / steps - ms.get("step", 0.0) - ms.get("reset", 0.0)
    phases["outside step: record kernel, copies"] = outside
    calls = dict(ms, **{"outside step: record kernel, copies": outside})
    return phases, calls


def _ms(graphed: float) -> str:
    """ms/step for printing: a difference of two wall times, so noise can make it <= 0."""
    return f"{graphed:.3f}" if graphed > 0 else f"n/a ({graphed:.3f}: noise, raise --steps)"


def _table(phases: dict, title: str) -> None:
    total = sum(phases.values())
    print(f"\n{title}\n")
    print("| phase | ms per step | share |")
    print("|---|---|---|")
    for p, ms in phases.items():
        print(f"| {p} | {ms:.3f} | {ms / total:.1%} |" if total > 0 else f"| {p} | {ms:.3f} | |")
    print(f"| **total** | **{total:.3f}** | |")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if min(args.worlds) < 1 or args.steps < 1:
        raise SystemExit("refine_profile: --worlds and --steps must be >= 1")
    if any(c and c < 4 for c in args.maxhullvert):
        raise SystemExit(f"refine_profile: --maxhullvert caps must be 0 or >= 4 (MuJoCo's "
                         f"minimum), got {args.maxhullvert}")
    from hoe_train.physics.backend_warp import WarpBackend
    from hoe_train.physics.config import PhysicsConfig
    from hoe_train.warp_runtime import warp

    wp = warp()
    scenes = _scenes(args)
    base_cfg = PhysicsConfig()
    solvers = args.solver or [(base_cfg.iterations, base_cfg.ls_iterations)]
    first_cfg = dataclasses.replace(base_cfg, iterations=solvers[0][0],
                                    ls_iterations=solvers[0][1])
    probe = WarpBackend(first_cfg, device=args.device)
    cuda = probe.device.startswith("cuda")
    print(f"# refine_profile: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, "
          f"commit {git_commit()}, Warp {wp.__version__}, device {probe.device}"
          + (f" ({wp.get_device(probe.device).name})" if cuda else ""))
    print(f"# command: python bench/refine_profile.py {shlex.join(argv or sys.argv[1:])}")
    print(f"# scenes: {args.scenes} ({len(scenes)}: {', '.join(s.name for s in scenes[:4])}"
          f"{', ...' if len(scenes) > 4 else ''}), S = {args.steps} steps, solver "
          f"{first_cfg.iterations}/{first_cfg.ls_iterations}, object hull vertices "
          f"{_hull_vertices(probe, scenes)}")
    report = dict(format="bench.refine_profile/1", commit=git_commit(), device=probe.device,
                  scenes=[s.name for s in scenes], steps=args.steps, worlds={}, sweep=[])
    breakdown = _breakdown_cuda if cuda else _breakdown_cpu
    how = ("GPU kernel time (wp.timing), no graph" if cuda
           else "wall time of mujoco-warp's calls on Warp's CPU device")
    for n in args.worlds:
        starts = _starts(scenes, n, args.seed)
        t0 = time.perf_counter()
        graphed = _ms_per_step(WarpBackend(first_cfg, device=args.device, graph=True), scenes,
                               starts, args.steps, wp)
        phases, parts = breakdown(WarpBackend(first_cfg, device=args.device, graph=False),
                                  scenes, starts, args.steps, wp)
        rate = f" ({n / graphed * 1e3 / 1e6:.3f} M world-steps/s)" if graphed > 0 else ""
        _table(phases, f"{n} worlds: {how}; ms/step with the graph {_ms(graphed)}{rate}; "
                       f"measured in {time.perf_counter() - t0:.1f} s")
        top = sorted(parts.items(), key=lambda kv: -kv[1])[:12]
        print("\n" + "\n".join(f"#   {ms:8.3f} ms  {k}" for k, ms in top))
        report["worlds"][n] = dict(ms_per_step_graph=graphed, phases=phases, parts=parts)

    sweep_n = args.sweep_worlds or max(args.worlds)
    variants = [(it, ls, 0) for it, ls in solvers[1:]] + [
        (first_cfg.iterations, first_cfg.ls_iterations, c) for c in args.maxhullvert if c]
    if variants:
        starts = _starts(scenes, sweep_n, args.seed)
        print(f"\nSweep at {sweep_n} worlds (ms/step with the graph; solve share from "
              f"{'GPU kernel time' if cuda else 'CPU wall time'}):\n")
        print("| iterations/ls_iterations | maxhullvert | object hull vertices | ms per step | "
              "solve share | collision share |")
        print("|---|---|---|---|---|---|")
        base = report["worlds"].get(sweep_n)
        if base is not None:
            tot = sum(base["phases"].values())
            print(f"| {first_cfg.iterations}/{first_cfg.ls_iterations} | none | "
                  f"{_hull_vertices(probe, scenes)} | {_ms(base['ms_per_step_graph'])} | "
                  f"{base['phases']['constraint solve'] / tot:.1%} | "
                  f"{(base['phases'][PHASES[0]] + base['phases'][PHASES[1]]) / tot:.1%} |")
        for it, ls, cap in variants:
            cfg = dataclasses.replace(base_cfg, iterations=it, ls_iterations=ls)
            with _hull_cap(cap) as capped:
                hull = _hull_vertices(probe if cfg == first_cfg else WarpBackend(
                    cfg, device=args.device), scenes)
                seen = len(capped)
                graphed = _ms_per_step(WarpBackend(cfg, device=args.device, graph=True),
                                       scenes, starts, args.steps, wp)
                phases, _ = breakdown(WarpBackend(cfg, device=args.device, graph=False),
                                      scenes, starts, args.steps, wp)
                if cap and len(capped) == seen:
                    raise SystemExit("refine_profile: WarpBackend compiled no MJCF through "
                                     "backend_warp.scene_mjcf: the maxhullvert cap did not "
                                     "reach it")
            tot = sum(phases.values())
            print(f"| {it}/{ls} | {cap or 'none'} | {hull} | {_ms(graphed)} | "
                  f"{phases['constraint solve'] / tot:.1%} | "
                  f"{(phases[PHASES[0]] + phases[PHASES[1]]) / tot:.1%} |")
            report["sweep"].append(dict(iterations=it, ls_iterations=ls, maxhullvert=cap,
                                        hull_vertices=hull, worlds=sweep_n,
                                        ms_per_step_graph=graphed, phases=phases))
    if args.out_dir:
        from hoe_train.refine.io import write_results  # atomic, non-finite -> null

        out = Path(args.out_dir) / "profile.json"
        write_results(out, report)
        print(f"\n# wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
