"""Training entry point: ``python train.py stage=1`` or ``python train.py stage=2``.

A thin Hydra wrapper (``conf/``); the work is done in :mod:`hoe_train.training.run`.
``python train.py task=joint_regressor`` fits the joint regressor on its own.
"""

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from hoe_train.cli_args import normalise_stage_override


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hoe_train.training.run import main as run

    code = run(cfg, Path(HydraConfig.get().runtime.output_dir))
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    sys.argv = normalise_stage_override(sys.argv)
    main()
