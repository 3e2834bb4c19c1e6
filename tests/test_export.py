"""hoe-export: checkpoint -> bundle -> load without Lightning or Hydra -> identical outputs;
TorchScript and ONNX parity; atomic writes; clear errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
_CACHE: dict = {}


def make_bundle(tmp_path_factory) -> dict:
    """One tiny trained-format setup per session: a synthetic sample, a HOEModule with a small
    decoder, its Lightning checkpoint (Trainer.save_checkpoint) and its bundle (TorchScript)."""
    if _CACHE:
        return _CACHE
    import lightning as L

    from hoe_train.data.shards import CanonicalDataset
    from hoe_train.data.synth_cli import write_synthetic
    from hoe_train.export import write_bundle
    from hoe_train.losses.objective import LossWeights
    from hoe_train.models.joint_regressor import fit_joint_regressor
    from hoe_train.models.network import NetConfig
    from hoe_train.training.module import HOEModule

    root = tmp_path_factory.mktemp("export")
    write_synthetic(root / "synth", 2, seed=5, batch_size=2, progress=False, hand_only=0.0,
                    object_only=0.0)
    sample = CanonicalDataset(root / "synth")[0]
    jr = fit_joint_regressor(steps=0, n_dirs=8, hidden=16, n_train=256, n_linear=256,
                             n_val=64)[0]
    torch.manual_seed(0)
    module = HOEModule(stage=1, net=NetConfig(decoder_channels=(32, 16, 8), head_hidden=32),
                       weights=LossWeights(), joint_regressor=jr, penetration=False).eval()
    with torch.no_grad():  # a non-zero parameter head, so beta/theta/phi are not all zero
        module.net.param_mlp[-1].weight.normal_(0, 1e-3)
    trainer = L.Trainer(logger=False, enable_checkpointing=False, accelerator="cpu",
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    ckpt = root / "tiny.ckpt"
    trainer.save_checkpoint(ckpt)
    bundle = write_bundle(ckpt, root / "bundle", torchscript=True)
    _CACHE.update(root=root, sample=sample, module=module, ckpt=ckpt, bundle=bundle)
    return _CACHE


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return make_bundle(tmp_path_factory)


_LOADER = """
import sys, torch
from hoe_train.export import load_bundle
p = load_bundle(sys.argv[1])
x = torch.load(sys.argv[2], weights_only=True)
out = p.network(x.float() / 255.0)
out["joints"] = p.joint_regressor(out["beta"], out["theta"])
torch.save(out, sys.argv[3])
bad = [m for m in sys.modules if m.split(".")[0] in ("lightning", "pytorch_lightning", "hydra",
                                                     "omegaconf")]
print("HEAVY", bad)
"""


def test_bundle_loads_without_lightning_and_gives_identical_outputs(setup, tmp_path):
    images = torch.as_tensor(np.stack([setup["sample"]["image"]] * 2)).permute(0, 3, 1, 2)
    images = images.contiguous()
    images[1] = images[1].flip(-1)
    torch.save(images, tmp_path / "x.pt")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", _LOADER, str(setup["bundle"]),
                           str(tmp_path / "x.pt"), str(tmp_path / "y.pt")],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "HEAVY []" in proc.stdout, proc.stdout
    got = torch.load(tmp_path / "y.pt", weights_only=True)
    m = setup["module"]
    with torch.no_grad():
        ref = m(images)
        ref["joints"] = m.joint_regressor(ref["beta"], ref["theta"])
    assert set(got) == set(ref)
    for k in ref:
        assert torch.equal(got[k], ref[k]), (k, (got[k] - ref[k]).abs().max())
    assert ref["phi"].abs().max() > 0  # the comparison is not of all-zero outputs


def test_bundle_config_is_plain_yaml_with_format_and_template(setup):
    import yaml

    cfg = yaml.safe_load((setup["bundle"] / "config.yaml").read_text())
    assert cfg["format"] == "hoe_train.bundle/2" and cfg["stage"] == 1
    assert cfg["net"]["decoder_channels"] == [32, 16, 8] and cfg["net"]["pretrained"] is None
    assert cfg["joint_regressor"] == {"n_dirs": 8, "hidden": 16}
    assert "weights.safetensors" in cfg["files"] and not (setup["bundle"] / "weights.pt").exists()
    with np.load(setup["bundle"] / "hand_template.npz", allow_pickle=False) as z:
        assert z["radii"].shape == (16, 3) and z["rest_rotations"].shape == (16, 3, 3)


def test_weights_are_safetensors_only(setup, monkeypatch):
    """weights.safetensors reads with safetensors alone (NumPy, then torch), never through
    torch.load or pickle, and holds exactly the net.* and joint_regressor.* weights."""
    import pickle

    import safetensors
    import safetensors.torch

    from hoe_train.export import FORMAT, load_bundle

    path = setup["bundle"] / "weights.safetensors"
    header_len = int.from_bytes(path.read_bytes()[:8], "little")  # the safetensors header
    header = json.loads(path.read_bytes()[8:8 + header_len])
    assert header["__metadata__"]["format"] == FORMAT
    assert json.loads(header["__metadata__"]["source"])["checkpoint"] == str(
        setup["ckpt"].resolve())

    def no_unpickling(*a, **k):
        raise AssertionError("unpickling while reading a bundle")

    monkeypatch.setattr(torch, "load", no_unpickling)
    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, no_unpickling)
    with safetensors.safe_open(str(path), framework="np") as f:
        assert f.metadata()["format"] == FORMAT
        np_keys = set(f.keys())
    weights = safetensors.torch.load_file(path)
    m = setup["module"]
    expected = {f"net.{k}": v for k, v in m.net.state_dict().items()}
    expected |= {f"joint_regressor.{k}": v for k, v in m.joint_regressor.state_dict().items()}
    assert set(weights) == np_keys == set(expected)
    for k, v in expected.items():
        assert torch.equal(weights[k], v), k
    load_bundle(setup["bundle"])  # the whole load unpickles nothing either


def test_old_format_bundle_asks_for_a_reexport(setup, tmp_path):
    """A format-1 bundle (weights.pt, torch.save) is refused with the folder, its format and
    the way out named."""
    import hashlib
    import shutil

    import safetensors.torch
    import yaml

    from hoe_train.export import BundleError, load_bundle

    old = tmp_path / "old_bundle"
    shutil.copytree(setup["bundle"], old)
    weights = safetensors.torch.load_file(old / "weights.safetensors")
    (old / "weights.safetensors").unlink()
    torch.save(weights, old / "weights.pt")
    cfg = yaml.safe_load((old / "config.yaml").read_text())
    files = {k: v for k, v in cfg["files"].items() if k != "weights.safetensors"}
    files["weights.pt"] = hashlib.sha256((old / "weights.pt").read_bytes()).hexdigest()
    cfg.update(format="hoe_train.bundle/1", files=files)
    (old / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    with pytest.raises(BundleError) as info:
        load_bundle(old)
    msg = str(info.value)
    assert "old_bundle" in msg and "'hoe_train.bundle/1'" in msg and "weights.pt" in msg
    assert "re-export" in msg and "hoe-export" in msg and "hoe_train.bundle/2" in msg
    cfg["format"] = "something/9"
    (old / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    with pytest.raises(BundleError, match="'format' is 'something/9'.*hoe-export"):
        load_bundle(old)


def test_torchscript_parity(setup):
    from hoe_train.export import TOLERANCE
    from hoe_train.models.network import normalise

    info = json.loads(json.dumps(__import__("yaml").safe_load(
        (setup["bundle"] / "config.yaml").read_text())["exports"]["torchscript"]))
    assert info["max_abs_diff"] <= TOLERANCE["atol"]
    ts = torch.jit.load(str(setup["bundle"] / info["file"]))
    x = normalise(torch.as_tensor(setup["sample"]["image"])[None])
    with torch.no_grad():
        ref, got = setup["module"].net(x), ts(x)
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], atol=TOLERANCE["atol"], rtol=TOLERANCE["rtol"])


def test_onnx_parity(setup, tmp_path):
    from hoe_train.export import write_bundle  # onnx and onnxruntime are dependencies

    out = write_bundle(setup["ckpt"], tmp_path / "b", onnx=True)
    import yaml

    info = yaml.safe_load((out / "config.yaml").read_text())["exports"]["onnx"]
    assert "max_abs_diff" in info and info["max_abs_diff"] <= 1e-4
    assert info["checked"].startswith("onnxruntime")


def test_onnx_without_the_package_is_a_clear_error(setup, tmp_path, monkeypatch):
    """An environment without onnx (it is optional at run time) gets one clear error line."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "onnx" else real(name, *a))
    from hoe_train.export.cli import main

    assert main([str(setup["ckpt"]), "--out", str(tmp_path / "b"), "--onnx"]) == 2
    assert not (tmp_path / "b").exists() and not list(tmp_path.iterdir())


def test_interrupted_export_leaves_no_bundle(setup, tmp_path, monkeypatch):
    from hoe_train.export import bundle

    def boom(path):
        raise KeyboardInterrupt

    monkeypatch.setattr(bundle, "_sha256", boom)
    with pytest.raises(KeyboardInterrupt):
        bundle.write_bundle(setup["ckpt"], tmp_path / "b")
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs_are_named(setup, tmp_path):
    import shutil

    from hoe_train.export import BundleError, load_bundle, write_bundle

    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(BundleError, match="junk.ckpt.*not a readable torch file"):
        write_bundle(junk, tmp_path / "b")
    with pytest.raises(BundleError, match="already exists"):
        write_bundle(setup["ckpt"], setup["bundle"])
    with pytest.raises(BundleError, match="no such folder"):
        load_bundle(tmp_path / "nope")
    copy = tmp_path / "copy"
    shutil.copytree(setup["bundle"], copy)
    with open(copy / "weights.safetensors", "ab") as f:
        f.write(b"x")
    with pytest.raises(BundleError, match="weights.safetensors.*sha256"):
        load_bundle(copy)


def test_corrupt_weights_are_refused_by_sha256(setup, tmp_path):
    """One flipped byte inside a tensor keeps a valid safetensors file: only the sha256 check
    catches it, and its message names the file."""
    import shutil

    from hoe_train.export import BundleError, load_bundle

    copy = tmp_path / "copy"
    shutil.copytree(setup["bundle"], copy)
    data = bytearray((copy / "weights.safetensors").read_bytes())
    data[-5] ^= 0xFF  # inside the last tensor's bytes, after the header
    (copy / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"file 'weights.safetensors' does not match its sha256"):
        load_bundle(copy)
