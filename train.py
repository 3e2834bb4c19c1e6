"""Training entry point: ``python train.py stage=1`` or ``python train.py stage=2``.

A thin Hydra wrapper; the work is done in the ``hoe_train`` package.
"""

import sys

import hydra
from omegaconf import DictConfig

from hoe_train.cli_args import normalise_stage_override

MISSING = (
    "train.py: the training data is ready at {data}, but stage {stage} training is not "
    "available yet: the network, losses and Lightning training loop arrive with issue 6."
)


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hoe_train.data.default import ensure_synthetic

    d = cfg.data
    data = ensure_synthetic(d.cache_dir, d.n, d.seed, workers=d.workers, hand_only=d.hand_only,
                            object_only=d.object_only)
    print(MISSING.format(data=data, stage=cfg.stage.number), file=sys.stderr)
    raise SystemExit(2)


if __name__ == "__main__":
    sys.argv = normalise_stage_override(sys.argv)
    main()
