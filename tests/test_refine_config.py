"""RefineConfig: the one home of the refinement's defaults. conf/refine/*.yaml agree with it,
the entry points take their defaults from it, and bad values are named."""

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from hoe_train.refine.config import CostConfig, RefineConfig, SamplerConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((ROOT / "conf" / "refine").glob("*.yaml")),
                         ids=lambda p: p.name)
def test_conf_refine_agrees_with_the_defaults(path):
    values = yaml.safe_load(path.read_text())
    fields = {f.name for f in dataclasses.fields(RefineConfig)}
    assert set(values) == fields, (sorted(set(values) - fields), sorted(fields - set(values)))
    loaded, default = RefineConfig.from_mapping(values), RefineConfig()
    for key in fields:
        assert getattr(loaded, key) == getattr(default, key), key


def test_defaults_come_from_the_sampler_and_cost():
    d = RefineConfig()
    assert d.sampler() == SamplerConfig() and d.cost_config() == CostConfig()


def test_cli_defaults_are_the_config_defaults():
    from hoe_train.inference.cli import build_parser as infer_parser
    from hoe_train.refine.cli import build_parser as refine_parser

    d = RefineConfig()
    ref = refine_parser().parse_args(["in.json", "--out", "o.json"])
    for key in ("iterations", "samples", "steps", "dof", "seed", "objective", "links",
                "backend", "device", "threads", "workers", "devices", "batch_scenes"):
        assert getattr(ref, key) == getattr(d, key), key
    assert ref.object_mode == d.object and tuple(ref.without) == d.without
    inf = infer_parser().parse_args(["x.png", "--bundle", "b", "--out", "o"])
    assert (inf.refine_iterations, inf.refine_samples, inf.refine_steps, inf.refine_backend) == (
        d.iterations, d.samples, d.steps, d.backend)


def test_the_paper_settings_are_written_once():
    """K = 30, N = 300, T = 120 as literal defaults (a field, a keyword or a flag default) only
    in refine/config.py."""
    pattern = re.compile(r"((iterations|samples|steps)\s*:\s*int\s*=|default\s*=)\s*"
                         r"(30|300|120)\b")
    found = [f"{p.relative_to(ROOT)}:{i}"
             for p in (ROOT / "hoe_train").rglob("*.py")
             if p != ROOT / "hoe_train/refine/config.py"
             for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not found, found


@pytest.mark.parametrize("change, message", [
    (dict(iterations=0), r"refine.iterations=0: expected an integer >= 1"),
    (dict(batch_scenes=True), r"refine.batch_scenes=True: expected an integer >= 1"),
    (dict(backend="bullet"), r"refine.backend='bullet': expected 'mujoco' or 'warp' or "
                                    r"'pybullet' or 'auto'"),
    (dict(links="capsule"), r"refine.links='capsule': expected 'ellipsoid' or 'mesh'"),
    (dict(workers=0), r"refine.workers must be a positive integer or 'auto', got 0"),
    (dict(devices="gpu"), r"refine.devices must be 'all' or a comma-separated list"),
    (dict(threads=0), r"refine.threads=0: expected null or an integer >= 1"),
    (dict(without=("grip",)), r"unknown terms \['grip'\]"),
])
def test_bad_values_are_named(change, message):
    with pytest.raises(ValueError, match=message):
        RefineConfig(**change)


def test_yaml_lists_and_strings_are_read():
    c = RefineConfig.from_mapping({"devices": [0, 1], "workers": "auto", "without": ["force"]})
    assert c.devices == (0, 1) and c.workers == "auto" and c.without == ("force",)
    with pytest.raises(ValueError, match=r"unknown keys \['speed'\]"):
        RefineConfig.from_mapping({"speed": 1})
