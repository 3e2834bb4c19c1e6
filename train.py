"""Training entry point: ``python train.py stage=1`` or ``python train.py stage=2``.

A thin Hydra wrapper; the work is done in the ``hoe_train`` package.
"""

import sys

import hydra
from omegaconf import DictConfig

from hoe_train.cli_args import normalise_stage_override

MISSING = (
    "train.py: stage {stage} training is not available yet. It needs the built-in synthetic "
    "dataset (`hoe-synth`, issue 4) and the network, losses and Lightning training loop (issue 6). "
    "What exists today: the ellipsoid geometry and the hand model (`hoe_train.geometry`, "
    "`hoe_train.hand`), tested by `make test`."
)


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(MISSING.format(stage=cfg.stage.number), file=sys.stderr)
    raise SystemExit(2)


if __name__ == "__main__":
    sys.argv = normalise_stage_override(sys.argv)
    main()
