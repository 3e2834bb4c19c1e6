"""Evaluation entry point: ``.venv/bin/python eval.py`` writes the paper's Tables 1-3.

A thin Hydra wrapper (``conf/eval.yaml``); the work is done in :mod:`hoe_train.evaluation.run`.
Examples: ``python eval.py checkpoint=PATH +datasets.dexycb=/data/canonical/dexycb``;
``python eval.py tables=[3] ablations.rows=[no_force,full]`` (one ablation row and the baseline);
``python eval.py --help`` lists every setting with its default.
"""

import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from hoe_train.cli_args import print_help_and_exit

CONF = Path(__file__).resolve().parent / "conf"


@hydra.main(config_path="conf", config_name="eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hoe_train.evaluation.schema import problems

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    found = problems(cfg)
    if found:  # named before any work; the folder Hydra made for the run goes again
        for line in found:
            print(f"eval.py: {line}", file=sys.stderr)
        if not cfg.out:
            shutil.rmtree(run_dir, ignore_errors=True)
            try:
                run_dir.parent.rmdir()  # outputs/eval/ when it held nothing else
            except OSError:
                pass
        raise SystemExit(2)
    from hoe_train.evaluation.run import main as run

    code = run(cfg, Path(cfg.out) if cfg.out else run_dir)
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    print_help_and_exit(sys.argv, CONF, "eval", "hoe_train.evaluation.schema:eval_help")
    sys.exit(main())
