"""Command-line helpers shared by the entry points: the Hydra scripts' ``stage=N`` and
``--help``, and the console scripts' help formatter."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

__all__ = ["normalise_stage_override", "print_help_and_exit", "plain", "HelpFormatter"]

_STAGE = re.compile(r"^(\+{0,2})stage=(\d+)$")


def normalise_stage_override(argv: list[str]) -> list[str]:
    """Rewrite ``stage=1`` / ``stage=2`` to the config-group options ``stage=s1`` / ``stage=s2``.

    Hydra parses ``1`` as an integer and refuses it as a config-group choice, yet
    ``python train.py stage=1`` is the documented command. Any other value is left for Hydra to
    validate (so ``stage=7`` fails there, listing the available options).
    """
    return [_STAGE.sub(r"\1stage=s\2", a) for a in argv]


def print_help_and_exit(argv: list[str], config_dir, config_name: str, render: str) -> None:
    """``--help`` / ``-h`` of a Hydra entry point: compose ``config_name`` from ``config_dir``
    with the other arguments as overrides (so ``trainer=ddp --help`` shows that group's
    defaults), print ``render(cfg)`` ("module:function", plain text) and exit 0. Hydra's own
    help stays under ``--hydra-help``. Returns without doing anything when neither flag is
    given."""
    if not any(a in ("--help", "-h") for a in argv[1:]):
        return
    import importlib

    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    overrides = [a for a in argv[1:] if a not in ("--help", "-h")]
    module, _, name = render.partition(":")
    try:
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        sys.exit(f"{Path(argv[0]).name}: {exc}")
    print(getattr(importlib.import_module(module), name)(cfg), end="")
    sys.exit(0)


_MARKUP = re.compile(r"``([^`]+)``|:[a-z]+:`~?([^`]+)`|`([^`]+)`")


def plain(text: str) -> str:
    """``text`` without docstring markup: double and single backquotes and ``:role:`x```
    references give their content."""
    return _MARKUP.sub(lambda m: next(g for g in m.groups() if g is not None), text)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """The console scripts' ``--help``: plain text (no docstring markup in the description,
    epilog or options) and each option's default where it says something: not for a flag
    (``store_true``), a default of None, or an option whose help already names its default."""

    def _get_help_string(self, action):
        text = plain(action.help or "")
        # identity, not equality: a default of 0 or 0.0 says something, False does not
        if (not action.option_strings or any(action.default is x for x in (None, False))
                or action.default == argparse.SUPPRESS or "default" in text):
            return text
        return f"{text} (default: %(default)s)"

    def _format_text(self, text):
        return super()._format_text(plain(text))
