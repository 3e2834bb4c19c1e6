"""Evaluation entry point: ``python eval.py`` writes the paper's Tables 1-3 (Markdown + CSV).

A thin Hydra wrapper (``conf/eval.yaml``); the work is done in :mod:`hoe_train.evaluation.run`.
Examples: ``python eval.py checkpoint=PATH datasets.dexycb=/data/canonical/dexycb``;
``python eval.py tables=[3] ablations.rows=[no_force,full]`` (one ablation row and the baseline).
"""

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hoe_train.evaluation.run import main as run

    code = run(cfg, Path(cfg.out) if cfg.out else Path(HydraConfig.get().runtime.output_dir))
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    sys.exit(main())
