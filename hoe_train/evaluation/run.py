"""``python eval.py``: the paper's Tables 1-3 for a trained network (config ``conf/eval.yaml``).

For each dataset (a canonical-format folder, or ``builtin``: a held-out synthetic set generated
with its own seed) the first ``limit`` samples are evaluated:

- Table 1: the network's estimates (Ours†) and the same refined by the sampler (Ours), against
  the annotations (:func:`~hoe_train.evaluation.estimates.state_metrics`) and for contact
  quality (:func:`~hoe_train.evaluation.simulate.contact_metrics`).
- Table 2: the annotated states (GT.) and the same refined (Ours‡), contact quality only.
- Table 3 (on ``table3_dataset``): one row per entry of ``ablations.rows``; each entry of
  ``ablations.defs`` names the paper's label, the ``refine`` fields it changes and, for the
  training ablations, the ``train`` override its network was trained with. Those networks are
  ``runs.<name>`` (a checkpoint, or null: the last finished stage-2 run whose saved
  configuration has that override, :func:`~hoe_train.training.folders.latest_run`); the run's
  ``config.yaml`` is checked against the override, so a row cannot silently come from the
  wrong network. Where no such run exists the row is written as "not
  run" with the command that trains it (``ablations.require_runs=true``: an error instead).

With ``sim2real.measurements`` (a CSV or JSON in the paper's CBF form, see
:mod:`~hoe_train.evaluation.sim2real`) the sim-to-real analysis of Fig. 7 is added (costs of
rows without one come from the scene JSON their ``state`` column names); ``tables=[]`` runs it
alone.

Outputs under ``out``: ``table{1,2,3}.md`` and ``.csv``, ``per_sample.npz`` (every metric per
sample, keyed ``<table>/<dataset>/<column>/<metric>``), histograms of the per-sample metrics
and the before/after refinement scatter (PNG), and ``summary.json``; each file is written
atomically, the tables last, so a failed run leaves no table that looks complete.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np
import yaml

from ..atomic import atomic_open, write_text
from ..training.folders import NoRunError, Run, latest_run, passed_over

__all__ = ["main", "EvalError", "find_run", "hasson_ready", "override_matches"]


class EvalError(ValueError):
    """A configuration value or input that cannot work; the message names the key or file."""


def _log(msg: str) -> None:
    """One line to stderr and to the run's log file (Hydra's ``eval.log``: the root logger's
    file handlers; the console already has the line)."""
    print(f"eval.py: {msg}", file=sys.stderr, flush=True)
    record = logging.LogRecord("eval.py", logging.INFO, __file__, 0, msg, None, None)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


# -- checkpoints and the runs of the training ablations --------------------------------------

def _parse_override(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise EvalError(f"ablation train override {text!r}: expected KEY=VALUE")
    key, value = text.split("=", 1)
    return key.strip(), yaml.safe_load(value)


def _select(cfg: dict, key: str):
    node = cfg
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return KeyError
        node = node[part]
    return node


def _run_config(ckpt: Path) -> dict | None:
    """The resolved training configuration saved beside a checkpoint (``<run>/config.yaml``)."""
    path = ckpt.parent.parent / "config.yaml"
    if not path.is_file():
        return None
    return yaml.safe_load(path.read_text())


def override_matches(cfg: dict, overrides: list[str]) -> bool:
    """Whether a saved training configuration carries every ``KEY=VALUE`` of ``overrides``."""
    for text in overrides:
        key, value = _parse_override(text)
        got = _select(cfg, key)
        if got is KeyError or got != value:
            return False
    return True


def find_run(output_dir, overrides: list[str], exclude: list[list[str]] = (), *,
             said: str = "checkpoint=latest") -> tuple[Run, list[Run]]:
    """The stage-2 run that finished last (:func:`~hoe_train.training.folders.latest_run`)
    whose configuration has every override (and none of the ``exclude`` sets completely), and
    the later unfinished such runs it passed over. Raises ``NoRunError`` naming what ``said``
    looked for when there is none."""
    def accept(run: Run) -> bool:
        cfg = _run_config(run.checkpoint)
        return cfg is not None and override_matches(cfg, overrides) and not any(
            ex and override_matches(cfg, ex) for ex in exclude)

    wanted = (f"trained with {' '.join(overrides)}" if overrides else
              "trained with none of the training ablations' overrides" if exclude else "")
    return latest_run(output_dir, "s2", said, finished=True, accept=accept, wanted=wanted,
                      train=" ".join(overrides))


def _checkpoint_of(value, key: str, output_dir, overrides: list[str], exclude) -> Path:
    if value in (None, "latest"):
        said = f"{key}={'null' if value is None else value}"
        try:
            run, skipped = find_run(output_dir, overrides, exclude, said=said)
        except NoRunError as exc:
            raise EvalError(str(exc)) from exc
        note = passed_over(said, run, skipped)
        if note:
            _log(f"WARNING {note}")
        return run.checkpoint
    path = Path(str(value))
    if not path.exists():
        raise EvalError(f"{key}={value!r}: no such checkpoint file or bundle folder")
    if overrides:
        cfg = _run_config(path) if path.is_file() else None
        if cfg is None:
            raise EvalError(f"{key}={value!r}: no training config.yaml beside the checkpoint, "
                            f"so it cannot be checked to be trained with {overrides}")
        if not override_matches(cfg, overrides):
            raise EvalError(f"{key}={value!r}: its run was not trained with {overrides} "
                            f"(see {path.parent.parent / 'config.yaml'})")
    return path


def _predictor(path: Path, device: str, workdir: Path):
    from ..export import load_bundle, write_bundle

    if path.is_dir():
        return load_bundle(path, device=device)
    bundle = workdir / f"bundle_{path.parent.parent.name}_{path.stem}"
    write_bundle(path, bundle, force=True)
    return load_bundle(bundle, device=device)


# -- datasets ---------------------------------------------------------------------------------

def _dataset(name: str, value, cfg) -> object:
    from ..data.shards import CanonicalDataset, DatasetError

    if value == "builtin":
        from ..data.default import ensure_synthetic

        s = cfg.synthetic
        root = ensure_synthetic(s.cache_dir, int(s.n), int(s.seed), hand_only=0.0,
                                object_only=0.0, device=str(s.device))
    else:
        root = Path(str(value))
    try:
        return CanonicalDataset(root)
    except (DatasetError, OSError, ValueError) as exc:
        raise EvalError(f"datasets.{name}={str(root)!r}: not a canonical-format dataset "
                        f"({exc})") from exc


# -- one evaluation ---------------------------------------------------------------------------

def _settings(base: dict, change: dict):
    from ..refine.config import RefineConfig

    try:
        return RefineConfig.from_mapping({**base, **change})
    except (TypeError, ValueError) as exc:
        raise EvalError(str(exc)) from exc


def hasson_ready() -> bool:
    """Whether "Disp. (Hasson)" can be computed (pybullet, the ``hasson`` extra, imports);
    where not, says why (once per call) and its rows are reported as not computed (n = 0)."""
    from ..metrics.hasson import require_pybullet

    try:
        require_pybullet()
    except ImportError as exc:
        _log(f"WARNING {exc}; its rows are reported as not computed (n = 0)")
        return False
    return True


def _metrics(est, samples, gt, settings, *, state: bool, segments: int, backend,
             hasson: bool) -> dict:
    from .estimates import state_metrics
    from .simulate import contact_metrics, scenes_of

    # The metric scenes use the paper's hand (ellipsoid links) in the estimate's DoF form.
    metric = dataclasses.replace(settings, links="ellipsoid", dof=est.dof)
    scenes, _ = scenes_of(est, samples, metric, gt=gt, is_gt=est is gt)
    out = contact_metrics(est, samples, scenes, gt=gt, is_gt=est is gt, backend=backend,
                          segments=segments, hasson=hasson)
    if state:
        out |= state_metrics(est, samples, gt, segments=segments)
    if est.cost_after is not None:
        out["sampler_cost_before"], out["sampler_cost_after"] = est.cost_before, est.cost_after
    return out


def _refined(est, samples, gt, settings, joint_regressor, label: str):
    from .estimates import refine_estimates
    from .simulate import scenes_of

    scenes, skipped = scenes_of(est, samples, settings, gt=gt, is_gt=est is gt)
    n = sum(s is not None for s in scenes)
    _log(f"{label}: refining {n} scenes (K={settings.iterations}, N={settings.samples}, "
         f"T={settings.steps}, {settings.backend}); {len(skipped)} left out")
    for line in skipped:
        _log(f"{label}: left out {line}")
    if n == 0:  # the row stays in its table, every cell counted missing ("-")
        _log(f"{label}: WARNING no sample can be refined ({'; '.join(skipped[:3])})")
        nan = np.full(len(est), np.nan)
        return dataclasses.replace(est, ok=np.zeros(len(est), dtype=bool), dof=settings.dof,
                                   joints=est.joints * np.nan, cost_before=nan,
                                   cost_after=nan.copy(), terms_after={})
    return refine_estimates(est, scenes, settings, joint_regressor=joint_regressor)


def _scene_cost(row, backend) -> float:
    """The stability cost C (Eqs. 5-6, T = 120) of a measurement's reconstructed scene: its
    ``state`` column names a ``hoe-refine`` input JSON holding the scene (the one whose name is
    the row's scene_id, or its only scene)."""
    from ..metrics.simulation import state_stability_cost
    from ..refine.io import InputError, load_scenes

    ref = row.extra.get("state") or ""
    where = f"sim2real scene {row.scene_id!r}"
    if not ref:
        raise EvalError(f"{where}: no cost and no 'state' column naming its scene JSON")
    try:
        scenes, _ = load_scenes(ref)
    except (InputError, ValueError, OSError) as exc:
        raise EvalError(f"{where}: state {ref!r}: {exc}") from exc
    named = [s for s in scenes if s.name == row.scene_id]
    if not named and len(scenes) != 1:
        raise EvalError(f"{where}: state {ref!r} holds {len(scenes)} scenes, none named "
                        f"{row.scene_id!r}")
    return float(state_stability_cost((named or scenes)[:1], backend).total[0])


def sim2real(cfg, out: Path, backend) -> list[Path]:
    """The sim-to-real analysis (paper Fig. 7) of ``cfg.sim2real.measurements``: costs filled
    from each row's scene where the file has none, then per category Pearson, Spearman and the
    fitted slope, written as sim2real.md / .csv and the scatter PNG."""
    from . import plots
    from .sim2real import MeasurementError, analyse, fill_costs, read_measurements

    path = cfg.sim2real.measurements
    try:
        rows = fill_costs(read_measurements(path), lambda r: _scene_cost(r, backend))
        result = analyse(rows, x=str(cfg.sim2real.x), min_points=int(cfg.sim2real.min_points),
                         source=str(path))
    except (MeasurementError, ValueError, OSError) as exc:
        raise EvalError(f"sim2real.measurements={str(path)!r}: {exc}") from exc
    return [result.write_markdown(out / "sim2real.md"), result.write_csv(out / "sim2real.csv"),
            plots.plot_sim2real(result, out / "sim2real.png")]


def evaluate(cfg, out: Path) -> dict:
    """Run the configured evaluation; returns the summary dict written to summary.json. The
    scratch folder ``out/.work`` (exported bundles) is removed at the end, failed or not."""
    import shutil

    try:
        return _evaluate(cfg, out)
    finally:
        shutil.rmtree(Path(out) / ".work", ignore_errors=True)


def _evaluate(cfg, out: Path) -> dict:
    from ..physics.backend_mujoco import MujocoBackend
    from ..physics.config import PhysicsConfig
    from . import plots
    from .estimates import gt_estimates, load_samples, network_estimates
    from .tables import plot_values, table1, table2, table3

    tables = sorted({int(t) for t in cfg.tables})
    if any(t not in (1, 2, 3) for t in tables) or not (tables or cfg.sim2real.measurements):
        raise EvalError(f"tables={list(cfg.tables)}: expected some of [1, 2, 3] (or [] with "
                        "sim2real.measurements)")
    if tables and not cfg.datasets:
        raise EvalError("datasets: give at least one (name: folder, or name: builtin)")
    import torch

    device = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" \
        else str(cfg.device)
    base = dict(cfg.refine)
    defs = {k: dict(v) for k, v in cfg.ablations.defs.items()}
    rows = list(cfg.ablations.rows)
    unknown = [r for r in rows if r not in defs]
    if unknown:
        raise EvalError(f"ablations.rows: unknown {unknown}; defined: {sorted(defs)}")
    train_sets = [list(d.get("train") or []) for d in defs.values() if d.get("train")]
    out.mkdir(parents=True, exist_ok=True)
    backend = MujocoBackend(PhysicsConfig(), threads=base.get("threads"))
    written = sim2real(cfg, out, backend) if cfg.sim2real.measurements else []
    if not tables:
        return _finish(out, {"checkpoint": None, "tables": [str(p) for p in written]})
    data = {name: load_samples(_dataset(name, value, cfg), cfg.limit)
            for name, value in cfg.datasets.items()}
    work = out / ".work"
    main_ckpt = _checkpoint_of(cfg.checkpoint, "checkpoint", cfg.paths.output_dir, [],
                               train_sets)
    _log(f"network: {main_ckpt}")
    predictor = _predictor(main_ckpt, device, work)
    full = _settings(base, {})
    seg = int(cfg.segments)
    hasson = hasson_ready()

    per: dict[str, dict] = {}
    t1, t2 = {}, {}
    # Reused by Table 3: (dataset, checkpoint) -> network estimates, and with the sampler's
    # settings -> their refinement.
    nets: dict = {}
    refined: dict = {}
    for name, samples in data.items():
        if not samples:
            raise EvalError(f"datasets.{name}: no samples")
        gt = gt_estimates(samples)
        if 1 in tables or 3 in tables:
            net = network_estimates(predictor, samples, batch_size=int(cfg.batch_size))
            nets[(name, str(main_ckpt))] = net
            _log(f"{name}: {int(net.ok.sum())}/{len(net)} network estimates placed")
        if 1 in tables:
            ref = _refined(net, samples, gt, full, predictor.joint_regressor,
                           f"table 1 {name}")
            refined[(name, str(main_ckpt), full)] = ref
            t1[name] = {"network": _metrics(net, samples, gt, full, state=True,
                                            segments=seg, backend=backend, hasson=hasson),
                        "full": _metrics(ref, samples, gt, full, state=True, segments=seg,
                                         backend=backend, hasson=hasson)}
        if 2 in tables:
            gref = _refined(gt, samples, gt, full, None, f"table 2 {name}")
            gref_metrics = _metrics(gref, samples, gt, full, state=False, segments=seg,
                                    backend=backend, hasson=hasson)
            t2[name] = {"gt": _metrics(gt, samples, gt, full, state=False, segments=seg,
                                       backend=backend, hasson=hasson),
                        "refined": gref_metrics}
        per[name] = {"samples": len(samples), "gt_ok": int(gt.ok.sum())}

    t3_rows = []
    if 3 in tables:
        ds = cfg.table3_dataset or next(iter(data))
        if ds not in data:
            raise EvalError(f"table3_dataset={ds!r}: not one of datasets {list(data)}")
        samples, gt = data[ds], gt_estimates(data[ds])
        for key in rows:
            d = defs[key]
            overrides = list(d.get("train") or [])
            how = (f"train.py stage=2 {' '.join(overrides)}; eval.py runs.{key}=CKPT"
                   if overrides else d.get("override") or "")
            missing = None
            if overrides and cfg.runs.get(key) is None and not cfg.ablations.require_runs:
                try:
                    find_run(cfg.paths.output_dir, overrides, said=f"runs.{key}=null")
                except NoRunError as exc:
                    missing = exc
            if missing is not None:
                # No network trained for this row yet: the row says so instead of failing
                # the whole evaluation (ablations.require_runs=true makes it an error).
                _log(f"table 3 {key}: WARNING {missing}; the row is reported as not run")
                t3_rows.append((key, str(d["label"]), f"not run: {how}", {}))
                continue
            if overrides:
                ck = _checkpoint_of(cfg.runs.get(key), f"runs.{key}", cfg.paths.output_dir,
                                    overrides, [])
                p = _predictor(ck, device, work)
            else:
                ck, p = main_ckpt, predictor
            if (ds, str(ck)) not in nets:
                nets[(ds, str(ck))] = network_estimates(p, samples,
                                                        batch_size=int(cfg.batch_size))
            settings = _settings(base, dict(d.get("refine") or {}))
            cached = (ds, str(ck), settings)
            if cached not in refined:
                refined[cached] = _refined(nets[(ds, str(ck))], samples, gt, settings,
                                           p.joint_regressor, f"table 3 {key}")
            est = refined[cached]
            m = _metrics(est, samples, gt, full, state=False, segments=seg, backend=backend,
                         hasson=hasson)
            t3_rows.append((key, str(d["label"]), how, m))

    arrays = {}
    for tname, tab in (("table1", t1), ("table2", t2)):
        for ds, cols in tab.items():
            for col, m in cols.items():
                arrays |= {f"{tname}/{ds}/{col}/{k}": np.asarray(v) for k, v in m.items()}
    for key, _, _, m in t3_rows:
        arrays |= {f"table3/{key}/{k}": np.asarray(v) for k, v in m.items()}
    with atomic_open(out / "per_sample.npz", "wb") as f:
        np.savez(f, **arrays)
    for ds, cols in t1.items():
        plots.plot_histograms(plot_values(cols["full"]), out / f"histograms_{ds}.png")
        c = cols["full"]
        if "sampler_cost_after" in c:
            plots.plot_refinement(c["sampler_cost_before"], c["sampler_cost_after"],
                                  out / f"refinement_{ds}.png")
    if t1:
        written += table1(t1).write(out)
    if t2:
        written += table2(t2).write(out)
    if t3_rows:
        written += table3(t3_rows, cfg.table3_dataset or next(iter(data))).write(out)
    return _finish(out, {"checkpoint": str(main_ckpt), "device": device, "datasets": per,
                         "refine": base, "tables": [str(p) for p in written]})


def _finish(out: Path, summary: dict) -> dict:
    write_text(out / "summary.json", json.dumps(summary, indent=2, default=str))
    return summary


def main(cfg, out: Path) -> int:
    try:
        summary = evaluate(cfg, Path(out))
    except EvalError as exc:
        _log(str(exc))
        return 2
    for p in summary["tables"]:
        if p.endswith(".md"):  # the tables and the sim-to-real summary
            print(Path(p).read_text())
    _log(f"wrote {', '.join(summary['tables'])}")
    return 0
