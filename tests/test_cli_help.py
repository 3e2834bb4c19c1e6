"""The console scripts' --help in plain text: no docstring markup, and a default shown only
where it says something (not None, not a flag's False, not twice)."""

import pytest


def test_plain_drops_docstring_markup():
    from hoe_train.cli_args import plain

    assert plain("``hoe-export``: see :func:`~a.b`, :class:`C` and `x`") == \
        "hoe-export: see a.b, C and x"
    assert plain("no markup (default: %(default)s)") == "no markup (default: %(default)s)"


@pytest.mark.parametrize("module", ["hoe_train.export.cli", "hoe_train.inference.cli",
                                    "hoe_train.refine.cli", "hoe_train.data.synth_cli",
                                    "hoe_train.data.convert.cli",
                                    "hoe_train.data.export_images"])
def test_help_is_plain_with_meaningful_defaults(module):
    import importlib

    text = importlib.import_module(module).build_parser().format_help()
    assert "`" not in text and ":func:" not in text and ":class:" not in text
    for noise in ("(default: None)", "(default: False)"):
        assert noise not in text.replace("\n", " ").replace("  ", " "), noise
    assert text.count("(default:") == text.replace("\n", " ").count("(default:")
    parser = importlib.import_module(module).build_parser()
    bare = [a.option_strings for a in parser._actions if a.option_strings and not a.help]
    assert not bare, f"options without a help text: {bare}"


def test_a_zero_default_is_shown():
    from hoe_train.data.synth_cli import build_parser

    text = " ".join(build_parser().format_help().split())
    assert "worker count) (default: 0)" in text  # --seed 0 is not False


def test_hoe_infer_help_names_its_defaults():
    from hoe_train.inference.cli import build_parser

    text = " ".join(build_parser().format_help().split())
    assert "--batch BATCH images per network batch (default: 16)" in text
    assert "(None: all cores) (default" not in text
