"""Training entry point: ``.venv/bin/python train.py stage=1`` or ``... stage=2``.

A thin Hydra wrapper (``conf/``); the work is done in :mod:`hoe_train.training.run`.
``python train.py task=joint_regressor`` fits the joint regressor on its own;
``python train.py --help`` lists every setting with its default.
"""

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from hoe_train.cli_args import normalise_stage_override, print_help_and_exit
from hoe_train.training.folders import register_resolvers

CONF = Path(__file__).resolve().parent / "conf"


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hoe_train.training.run import main as run

    hc = HydraConfig.get()
    code = run(cfg, Path(hc.runtime.output_dir), list(hc.overrides.task))
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    sys.argv = normalise_stage_override(sys.argv)
    register_resolvers()
    print_help_and_exit(sys.argv, CONF, "config", "hoe_train.training.schema:train_help")
    main()
