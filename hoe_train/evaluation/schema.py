"""Every setting of ``python eval.py``: its accepted values and what it does.

The defaults live in ``conf/eval.yaml``, ``conf/refine/paper.yaml`` and
``conf/ablations/paper.yaml``; :func:`problems` checks a composed configuration before any
work (the ``refine`` keys through :class:`~hoe_train.refine.config.RefineConfig` itself, the one
home of their rules), and :func:`eval_help` writes ``eval.py --help``. Light: OmegaConf and
NumPy only.
"""

from __future__ import annotations

import re
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ..config_schema import (
    ANY,
    BOOL,
    NULL,
    Check,
    Setting,
    check,
    choice,
    help_text,
    integer,
    show,
    text,
)
from ..physics.backend import AUTO, backend_names
from ..physics.config import LINK_MODES
from ..physics.decompose import OBJECT_MODES
from ..refine.config import COST_FORMS, TERMS, RefineConfig

__all__ = ["SCHEMA", "problems", "eval_help"]

_FOLDER = text("a folder path")
_DEVICE = text("auto, cpu, cuda or cuda:N",
               lambda v: re.fullmatch(r"auto|cpu|cuda(:\d+)?", v) is not None)
_NETWORK = text("a .ckpt file or a bundle folder (hoe-export)", lambda v: Path(v).exists())


def _refine(key: str, expected: str, doc: str) -> Setting:
    """A ``refine.KEY`` setting, accepted where RefineConfig accepts the value alone."""
    def ok(value) -> bool:
        try:
            RefineConfig(**{key: value})
        except (TypeError, ValueError):
            return False
        return True

    return Setting(Check(expected, ok), doc)


def _one_of(values) -> str:
    return "one of " + ", ".join(values)


SCHEMA: dict[str, Setting] = {
    "checkpoint": Setting(choice("latest") | _NETWORK,
                          "the network: latest (the stage-2 run that finished last, trained with "
                          "none of the training ablations' overrides; later unfinished runs "
                          "are named), a stage-2 .ckpt or a bundle folder"),
    "datasets.*": Setting(choice("builtin") | text("a dataset folder",
                                                   lambda v: Path(v).is_dir()),
                          "the datasets evaluated, by name: a canonical-format folder "
                          "(hoe-convert, hoe-synth) or builtin (the held-out synthetic set); add "
                          "one with +datasets.NAME=DIR"),
    "synthetic.cache_dir": Setting(_FOLDER, "where the builtin set is generated on first use"),
    "synthetic.n": Setting(integer(1), "samples of the builtin set"),
    "synthetic.seed": Setting(integer(0), "seed of the builtin set (unseen in training)"),
    "synthetic.device": Setting(_DEVICE, "generation device of the builtin set"),
    "tables": Setting(Check("a list of some of 1, 2, 3",
                            lambda v: isinstance(v, list) and all(t in (1, 2, 3) for t in v)),
                      "the paper's tables to write"),
    "table3_dataset": Setting(NULL | text("a name in datasets"),
                              "the dataset of Table 3 (null: the first)"),
    "limit": Setting(NULL | integer(1), "samples per dataset (null: all)"),
    "device": Setting(_DEVICE, "the network's device"),
    "batch_size": Setting(integer(1), "images per network batch"),
    "segments": Setting(integer(3), "tessellation of the ellipsoid hand's mesh (masks, "
                                    "intersections)"),
    "runs.no_lin": Setting(NULL | _NETWORK, "the network of Table 3's w/o L_in row (null: the "
                                            "stage-2 run with its training override that "
                                            "finished last)"),
    "runs.no_pretrain": Setting(NULL | _NETWORK, "the network of the w/o pre-trained row (null: "
                                                 "the last finished with its override)"),
    "sim2real.measurements": Setting(NULL | text("an existing file", lambda v: Path(v).is_file()),
                                     "the sim-to-real analysis (paper Fig. 7): a measurement "
                                     "file (layout in hoe_train/evaluation/sim2real.py); null: "
                                     "not run"),
    "sim2real.x": Setting(choice("force", "cost"), "Fig. 7's x axis"),
    "sim2real.min_points": Setting(integer(3), "fewest scenes of a category for its line"),
    "out": Setting(NULL | _FOLDER, "output folder (null: outputs/eval/<time>/)"),
    "paths.root_dir": Setting(_FOLDER, "base folder of data/ and outputs/ (environment "
                                       "HOE_ROOT, else the current folder)"),
    "paths.data_dir": Setting(_FOLDER, "generated data"),
    "paths.output_dir": Setting(_FOLDER, "where the training runs are found and eval writes"),
    # the sampler (conf/refine/paper.yaml; hoe-refine's flags)
    "refine.iterations": _refine("iterations", "an integer >= 1", "sampler iterations K"),
    "refine.samples": _refine("samples", "an integer >= 1", "samples per iteration N"),
    "refine.steps": _refine("steps", "an integer >= 1", "simulated steps per sample T"),
    "refine.dof": _refine("dof", "20 or 45", "hinge DoFs of the sampled hand"),
    "refine.seed": _refine("seed", "an integer >= 0", "seed of every random draw"),
    "refine.stop_patience": _refine("stop_patience", "null or an integer >= 1",
                                    "convergence stop: end once no best cost fell by "
                                    "stop_tolerance over this many iterations (null: off)"),
    "refine.stop_tolerance": _refine("stop_tolerance", "a number in [0, 1)",
                                     "relative fall of the convergence stop"),
    "refine.objective": _refine("objective", "one of stability, displacement",
                                "what the sampler minimises"),
    "refine.cost": _refine("cost", _one_of(COST_FORMS),
                           "the cost's form: held (terms in units of a tolerance) or paper "
                           "(Eq. 6 as published)"),
    "refine.without": _refine("without", "a list of some of " + ", ".join(TERMS),
                              "cost terms switched off"),
    "refine.hand_scale": _refine("hand_scale", "a length > 0 in metres",
                                 "held form: the trust region's scale, the estimate's "
                                 "uncertainty [m]"),
    "refine.penetration_scale": _refine("penetration_scale", "a length > 0 in metres",
                                        "held form: the interpenetration that costs 1 [m]"),
    "refine.links": _refine("links", _one_of(LINK_MODES), "hand links as ellipsoids or mesh "
                                                          "segments"),
    "refine.object": _refine("object", _one_of(OBJECT_MODES),
                             "the object's collision shape (mesh: its hull if convex, else a "
                             "convex decomposition)"),
    "refine.backend": _refine("backend", _one_of((*backend_names(), AUTO)),
                              "physics engine (auto: mujoco-warp on CUDA where a GPU is "
                              "visible, else MuJoCo C)"),
    "refine.device": _refine("device", "null, cpu, cuda or cuda:N", "the backend's Warp device"),
    "refine.threads": _refine("threads", "null or an integer >= 1",
                              "MuJoCo C threads per worker (null: the cores divided among them)"),
    "refine.workers": _refine("workers", "null, an integer >= 1 or auto",
                              "worker processes (null: 1, or one per devices entry)"),
    "refine.devices": _refine("devices", "null, all or a list of GPU indices",
                              "GPUs to spread the scenes over"),
    "refine.batch_scenes": _refine("batch_scenes", "an integer >= 1",
                                   "scenes whose samples share one backend launch"),
    "refine.contacts": _refine("contacts", "true or false", "report each refined state's "
                                                            "contacts"),
    # Table 3's rows (conf/ablations/paper.yaml)
    "ablations.require_runs": Setting(BOOL, "a training ablation without its stage-2 run is an "
                                            "error (false: its row says how to train it)"),
    "ablations.rows": Setting(Check("a list of names in ablations.defs",
                                    lambda v: isinstance(v, list)
                                    and all(isinstance(x, str) for x in v)),
                              "the rows of Table 3, in order"),
    "ablations.defs.*": Setting(ANY, "a row: label, and its train overrides, refine fields and "
                                     "eval.py override (see conf/ablations/paper.yaml)"),
}


def problems(cfg: DictConfig) -> list[str]:
    """What is wrong with a composed ``eval.py`` configuration, one line per problem."""
    found = check(cfg, SCHEMA)
    if found:
        return found
    extra = []
    try:
        RefineConfig.from_mapping(OmegaConf.to_container(cfg.refine, resolve=True))
    except (TypeError, ValueError) as exc:
        extra.append(str(exc))
    unknown = [r for r in cfg.ablations.rows if r not in cfg.ablations.defs]
    if unknown:
        rows = OmegaConf.to_container(cfg.ablations.rows)
        extra.append(f"ablations.rows={show(rows)}: unknown {unknown}; expected "
                     f"names in ablations.defs ({', '.join(cfg.ablations.defs)})")
    if not cfg.tables and not cfg.sim2real.measurements:
        extra.append("tables=[]: expected some of 1, 2, 3 (or sim2real.measurements)")
    if cfg.tables and not cfg.datasets:
        extra.append("datasets: expected at least one (+datasets.NAME=DIR or NAME=builtin)")
    if cfg.table3_dataset is not None and cfg.table3_dataset not in cfg.datasets:
        extra.append(f"table3_dataset={cfg.table3_dataset}: expected one of datasets "
                     f"({', '.join(cfg.datasets)})")
    return extra


ABOUT = """\
Writes the paper's Tables 1-3 (Sec. 4) for a trained network as Markdown and CSV, with
per-sample metrics, histograms and the before/after refinement scatter, into
outputs/eval/<time>/ (or out=DIR). By default: the last finished stage-2 run on the 64 held-out
synthetic samples, the sampler at the paper's K = 30, N = 300, T = 120; limit=8
refine.iterations=10 gives a quick look.

Run it inside the project's virtual environment: .venv/bin/python eval.py KEY=VALUE ...
(make venv creates it; or run source .venv/bin/activate first). Values are YAML: null, true,
[1,2]. --hydra-help lists Hydra's own options."""


def eval_help(cfg: DictConfig) -> str:
    """The text of ``eval.py --help`` for the composed ``cfg`` (its defaults shown)."""
    return help_text(cfg, SCHEMA, usage="eval.py [KEY=VALUE ...]", about=ABOUT)
