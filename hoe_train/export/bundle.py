"""The export bundle: a trained network as a self-describing folder that loads without Lightning.

Layout of ``BUNDLE/`` (format :data:`FORMAT`):

- ``config.yaml``: ``format``, ``stage``, ``net`` (the :class:`NetConfig` fields, ``pretrained``
  cleared: the weights are in the bundle), ``joint_regressor`` (``n_dirs``, ``hidden``),
  ``hand_template`` (file name and array shapes), ``source`` (the checkpoint, its epoch and
  step), ``files`` (sha256 of every other file, checked on load) and ``exports`` (per optional
  export its file, the largest absolute difference from PyTorch and the tolerance it passed).
- ``weights.safetensors``: a weights-only safetensors file (``safetensors.torch.save_file``) of
  a flat ``{name: tensor}`` dict of contiguous CPU tensors (``net.*`` the :class:`HOENet`,
  ``joint_regressor.*`` the :class:`JointRegressor`); no pickle, so ``safetensors`` alone reads
  it (``safetensors.torch.load_file``, or ``safe_open`` with NumPy). Its metadata repeats
  ``format`` and ``source`` (JSON of the config's ``source``).
- ``hand_template.npz``: the :class:`HandTemplate` arrays (radii (16, 3) [m], rest_rotations
  (16, 3, 3), attach (16, 3), anchor (16, 3), object_offset (3,) [m]), read with
  ``allow_pickle=False``.
- optional ``net.torchscript.pt`` (``torch.jit.trace``) and ``net.onnx`` (``torch.onnx.export``,
  needs the ``onnx`` package; parity checked with ``onnxruntime`` where installed). Each maps
  ImageNet-normalised images (B, 3, 256, 256) to the seven outputs of ``OUTPUT_KEYS``.

Format history: ``hoe_train.bundle/1`` kept the weights in ``weights.pt`` (``torch.save``);
``hoe_train.bundle/2`` keeps them in ``weights.safetensors``. :func:`load_bundle` reads the
current format only and asks for a re-export (``hoe-export``) of an older bundle.

Writes are atomic: everything goes to a hidden temporary folder beside ``BUNDLE`` that is
renamed into place last, so an interrupted export leaves no folder that looks like a bundle.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import safetensors.torch
import torch
import yaml

__all__ = ["FORMAT", "WEIGHTS", "BundleError", "TOLERANCE", "write_bundle", "load_bundle",
           "read_config"]

FORMAT = "hoe_train.bundle/2"
WEIGHTS = "weights.safetensors"
_OLD_FORMATS = {"hoe_train.bundle/1": "weights.pt"}  # format -> its weights file
# Export parity: |exported - PyTorch| <= atol + rtol * |PyTorch| for every output element.
TOLERANCE = {"atol": 1e-4, "rtol": 1e-4}
_TEMPLATE_KEYS = ("radii", "rest_rotations", "attach", "anchor", "object_offset")


class BundleError(ValueError):
    """A checkpoint that cannot be exported or a bundle that cannot be loaded; the message
    names the file and the key."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_checkpoint(path: Path) -> dict:
    if not path.is_file():
        raise BundleError(f"checkpoint {str(path)!r}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - older checkpoints pickle Lightning objects
        pass
    try:  # the user's own checkpoint: trusted input of the export step, never of loading
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001
        raise BundleError(f"checkpoint {str(path)!r}: not a readable torch file "
                          f"({type(exc).__name__}: {exc})") from exc


def _split_state(ckpt: dict, where: str, joint_regressor) -> tuple[dict, dict, dict, int]:
    """(net state, joint-regressor state, joint-regressor shape, stage) of a HOEModule ckpt."""
    from ..models.network import NetConfig

    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise BundleError(f"{where}: key 'state_dict' missing: not a Lightning checkpoint")
    hp = ckpt.get("hyper_parameters")
    if not isinstance(hp, dict) or not isinstance(hp.get("net"), dict):
        raise BundleError(f"{where}: key 'hyper_parameters.net' missing: not a HOEModule "
                          "checkpoint (train.py writes them)")
    fields = {f.name for f in dataclasses.fields(NetConfig)}
    unknown = sorted(set(hp["net"]) - fields)
    if unknown:
        raise BundleError(f"{where}: hyper_parameters.net has unknown keys {unknown}")
    net_cfg = dict(hp["net"], pretrained=None)
    net_cfg["decoder_channels"] = [int(c) for c in net_cfg.get("decoder_channels", (256, 128, 64))]
    state = ckpt["state_dict"]
    net = {k[4:]: v for k, v in state.items() if k.startswith("net.")}
    if not net:
        raise BundleError(f"{where}: no 'net.*' weights in state_dict")
    if joint_regressor is not None:
        jr = {k: v for k, v in joint_regressor.state_dict().items()}
    else:
        jr = {k[16:]: v for k, v in state.items() if k.startswith("joint_regressor.")}
    if "mlp.0.weight" not in jr:
        raise BundleError(f"{where}: no 'joint_regressor.*' weights in state_dict; pass "
                          "--joint-regressor data/joint_regressor.pt")
    hidden, features = jr["mlp.0.weight"].shape
    shape = {"n_dirs": int(features) // 48, "hidden": int(hidden)}
    return {"net": net_cfg, "stage": int(hp.get("stage", 0))}, net, jr, shape


def _max_diff(ref: dict, got: dict, where: str) -> float:
    worst = 0.0
    for key, r in ref.items():
        g = got[key]
        if tuple(g.shape) != tuple(r.shape):
            raise BundleError(f"{where}: output {key!r} has shape {tuple(g.shape)}, PyTorch "
                              f"gives {tuple(r.shape)}")
        diff = (g.double() - r.double()).abs()
        bad = diff > TOLERANCE["atol"] + TOLERANCE["rtol"] * r.double().abs()
        if bool(bad.any()):
            raise BundleError(f"{where}: output {key!r} differs from PyTorch by up to "
                              f"{float(diff.max()):.3g} (tolerance {TOLERANCE})")
        worst = max(worst, float(diff.max()))
    return worst


def _check_inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Trace input (batch 2) and check input (batch 3, other values): a trace that baked in
    its example's batch size fails the check."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, 3, 256, 256, generator=g), torch.randn(3, 3, 256, 256, generator=g)


def _export_torchscript(net, folder: Path) -> dict:
    example, check = _check_inputs()
    with torch.no_grad():
        traced = torch.jit.trace(net, (example,), strict=False, check_trace=False)
        path = folder / "net.torchscript.pt"
        traced.save(str(path))
        loaded = torch.jit.load(str(path), map_location="cpu")
        diff = _max_diff(net(check), loaded(check), "TorchScript export")
    return {"file": path.name, "max_abs_diff": diff, "tolerance": dict(TOLERANCE),
            "checked": "torch.jit.load, batch 3 (traced at batch 2)"}


def _export_onnx(net, folder: Path) -> dict:
    import importlib.util

    from ..models.network import OUTPUT_KEYS

    if importlib.util.find_spec("onnx") is None:
        raise BundleError("--onnx: the 'onnx' package is not installed (torch.onnx.export "
                          "needs it); install onnx (and onnxruntime for the parity check)")
    example, check = _check_inputs()
    path = folder / "net.onnx"
    axes = {"images": {0: "batch"}, **{k: {0: "batch"} for k in OUTPUT_KEYS}}
    with torch.no_grad():
        torch.onnx.export(net, (example,), str(path), input_names=["images"],
                          output_names=list(OUTPUT_KEYS), dynamic_axes=axes, dynamo=False)
    info = {"file": path.name, "tolerance": dict(TOLERANCE)}
    if importlib.util.find_spec("onnxruntime") is None:
        info["checked"] = "not checked: onnxruntime is not installed"
        return info
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(list(OUTPUT_KEYS), {"images": check.numpy()})
    with torch.no_grad():
        ref = net(check)
    info["max_abs_diff"] = _max_diff(ref, {k: torch.from_numpy(v) for k, v in
                                           zip(OUTPUT_KEYS, got, strict=True)}, "ONNX export")
    info["checked"] = "onnxruntime CPUExecutionProvider, batch 3 (exported at batch 2)"
    return info


def write_bundle(checkpoint, out, *, onnx: bool = False, torchscript: bool = False,
                 joint_regressor=None, force: bool = False) -> Path:
    """Export the HOEModule checkpoint ``checkpoint`` (.ckpt) to the bundle folder ``out``.

    ``joint_regressor``: a :class:`JointRegressor` to bundle instead of the checkpoint's own
    ``joint_regressor.*`` weights. ``force``: replace an existing ``out``. Raises BundleError
    (file and key named) for a checkpoint that is not a HOEModule's, an existing ``out``
    without ``force``, or an export that does not match PyTorch within :data:`TOLERANCE`.
    Returns ``out``.
    """
    from ..hand.template import default_template
    from ..models.joint_regressor import JointRegressor
    from ..models.network import HOENet, NetConfig

    checkpoint, out = Path(checkpoint), Path(out)
    if out.exists() and not force:
        raise BundleError(f"{str(out)!r} already exists; pass --force to replace it")
    ckpt = _read_checkpoint(checkpoint)
    cfg, net_state, jr_state, jr_shape = _split_state(ckpt, str(checkpoint), joint_regressor)
    net_cfg = NetConfig(**dict(cfg["net"], decoder_channels=tuple(cfg["net"]["decoder_channels"])))
    net = HOENet(net_cfg).eval()
    jr = JointRegressor(**jr_shape).eval()
    try:
        net.load_state_dict(net_state, strict=True)
        jr.load_state_dict(jr_state, strict=True)
    except RuntimeError as exc:
        raise BundleError(f"{checkpoint}: weights do not match the configuration in "
                          f"hyper_parameters: {exc}") from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        weights = {f"net.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
        weights |= {f"joint_regressor.{k}": v.detach().cpu().contiguous()
                    for k, v in jr.state_dict().items()}
        source = {"checkpoint": str(checkpoint.resolve()), "epoch": ckpt.get("epoch"),
                  "global_step": ckpt.get("global_step"),
                  "exported": datetime.datetime.now(datetime.UTC).isoformat()}
        safetensors.torch.save_file(weights, tmp / WEIGHTS,
                                    metadata={"format": FORMAT, "source": json.dumps(source)})
        template = default_template()
        np.savez(tmp / "hand_template.npz",
                 **{k: np.asarray(getattr(template, k), np.float64) for k in _TEMPLATE_KEYS})
        exports = {}
        if torchscript:
            exports["torchscript"] = _export_torchscript(net, tmp)
        if onnx:
            exports["onnx"] = _export_onnx(net, tmp)
        config = {
            "format": FORMAT, "stage": cfg["stage"], "net": cfg["net"],
            "joint_regressor": jr_shape,
            "hand_template": {"file": "hand_template.npz",
                              "arrays": {k: list(np.shape(getattr(template, k)))
                                         for k in _TEMPLATE_KEYS}},
            "input": {"size": 256, "layout": "(B, 3, 256, 256) RGB, ImageNet-normalised"},
            "source": source,
            "exports": exports,
            "files": {p.name: _sha256(p) for p in sorted(tmp.iterdir())},
        }
        (tmp / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
        if out.exists():  # force: move the old bundle aside only once the new one is complete
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def read_config(path) -> dict:
    """The checked ``config.yaml`` of the bundle folder ``path`` (``yaml.safe_load``); raises
    BundleError naming the folder, the file or the key that is wrong."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"bundle {str(path)!r}: no such folder (hoe-export CKPT --out "
                          f"{path} writes one)")
    cfg_path = path / "config.yaml"
    if not cfg_path.is_file():
        raise BundleError(f"bundle {str(path)!r}: no config.yaml: not a bundle, or an "
                          "interrupted export")
    try:
        cfg = yaml.safe_load(cfg_path.read_text())
    except yaml.YAMLError as exc:
        raise BundleError(f"{cfg_path}: not valid YAML ({exc})") from exc
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        got = cfg.get("format") if isinstance(cfg, dict) else type(cfg).__name__
        if isinstance(got, str) and got in _OLD_FORMATS:
            raise BundleError(f"bundle {str(path)!r}: format {got!r} ({_OLD_FORMATS[got]}) is "
                              f"no longer read; this version reads {FORMAT!r} ({WEIGHTS}): "
                              f"re-export it with hoe-export CKPT --out {path}")
        raise BundleError(f"{cfg_path}: key 'format' is {got!r}, expected {FORMAT!r} "
                          "(re-export with hoe-export)")
    for key in ("net", "joint_regressor", "files"):
        if not isinstance(cfg.get(key), dict):
            raise BundleError(f"{cfg_path}: key {key!r} missing or not a mapping")
    for name, digest in cfg["files"].items():
        f = path / name
        if not f.is_file():
            raise BundleError(f"bundle {str(path)!r}: file {name!r} listed in config.yaml is "
                              "missing")
        if _sha256(f) != digest:
            raise BundleError(f"bundle {str(path)!r}: file {name!r} does not match its sha256 "
                              "in config.yaml (corrupt or edited)")
    return cfg


def load_bundle(path, *, device: str | torch.device = "cpu"):
    """Load the bundle folder ``path`` as a :class:`~hoe_train.inference.predict.Predictor`
    on ``device``. Needs neither Lightning nor Hydra, and unpickles nothing: ``yaml.safe_load``,
    ``safetensors.torch.load_file`` and ``np.load(allow_pickle=False)`` only. A bundle of an
    older format raises BundleError asking for a re-export with ``hoe-export``."""
    from ..hand.model import HandModel
    from ..hand.template import HandTemplate
    from ..inference.predict import Predictor
    from ..models.joint_regressor import JointRegressor
    from ..models.network import HOENet, NetConfig

    path = Path(path)
    cfg = read_config(path)
    try:
        net_cfg = NetConfig(**dict(cfg["net"],
                                   decoder_channels=tuple(cfg["net"]["decoder_channels"])))
        jr = JointRegressor(**cfg["joint_regressor"])
    except (TypeError, KeyError, ValueError) as exc:
        raise BundleError(f"{path / 'config.yaml'}: bad 'net' or 'joint_regressor': {exc}") from exc
    if WEIGHTS not in cfg["files"]:
        raise BundleError(f"{path / 'config.yaml'}: key 'files' does not list {WEIGHTS!r}")
    try:
        weights = safetensors.torch.load_file(path / WEIGHTS, device="cpu")
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types
        raise BundleError(f"{path / WEIGHTS}: not a readable safetensors file "
                          f"({type(exc).__name__}: {exc})") from exc
    with np.load(path / cfg["hand_template"]["file"], allow_pickle=False) as z:
        template = HandTemplate(**{k: np.asarray(z[k]) for k in _TEMPLATE_KEYS})
    net = HOENet(net_cfg)
    try:
        net.load_state_dict({k[4:]: v for k, v in weights.items() if k.startswith("net.")})
        jr.load_state_dict({k[16:]: v for k, v in weights.items()
                            if k.startswith("joint_regressor.")})
    except RuntimeError as exc:
        raise BundleError(f"{path / WEIGHTS}: does not match config.yaml: {exc}") from exc
    jr.hand_model = HandModel(template)  # the bundle's template, not the installed default
    return Predictor(net, jr, HandModel(template), config=cfg, device=device)
