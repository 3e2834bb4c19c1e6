"""Command-line argument normalisation shared by the Hydra entry points."""

from __future__ import annotations

import re

__all__ = ["normalise_stage_override"]

_STAGE = re.compile(r"^(\+{0,2})stage=(\d+)$")


def normalise_stage_override(argv: list[str]) -> list[str]:
    """Rewrite ``stage=1`` / ``stage=2`` to the config-group options ``stage=s1`` / ``stage=s2``.

    Hydra parses ``1`` as an integer and refuses it as a config-group choice, yet
    ``python train.py stage=1`` is the documented command. Any other value is left for Hydra to
    validate (so ``stage=7`` fails there, listing the available options).
    """
    return [_STAGE.sub(r"\1stage=s\2", a) for a in argv]
