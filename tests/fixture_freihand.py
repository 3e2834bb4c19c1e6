"""A small FreiHAND v2 tree in the real layout, built from a known camera-frame hand.

``build(root, n_frames=N)`` writes ROOT/training_{K,xyz,mano,scale}.json (N entries),
ROOT/training/rgb/%08d.jpg (4 N images, 224 x 224: image i shows annotation i % N),
ROOT/training/mask/%08d.jpg (N JPEG masks) and the same for the "evaluation" split
(evaluation_*.json, evaluation/rgb/, one version, no masks). Each annotation is a right hand
posed with the fake MANO (flat_hand_mean=False, FreiHAND fingertips) and translated so that it
sits 0.5-0.7 m in front of the camera; training_mano.json holds no translation, as in the real
set. The returned ground truth is in the camera frame (OpenCV axes, metres).

Also the MANO helpers the DexYCB and HO3D fixtures share: :func:`mano_raws`,
:func:`mano_model`, :func:`project`, :func:`splat`, :func:`background`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from PIL import Image

from hoe_train.mano import ManoLayer, ManoModel

SIZE = 224
VERSIONS = 4  # gs, hom, sample, auto


def fake_mano_raw(seed: int, side: str) -> dict:
    """A fake MANO pickle dict: hoe_train.mano.fake's hand-like one, else test_mano's."""
    try:
        from hoe_train.mano.fake import fake_mano_raw as make
    except ImportError:
        from test_mano import fake_raw as make
    return make(seed, side)


def mano_raws(mano_raw: dict | None, seed: int, sides=("right",)) -> dict[str, dict]:
    """{side: raw MANO dict}: ``mano_raw`` is one raw dict (the right hand), a {side: raw}
    mapping, or None; missing sides are made with :func:`fake_mano_raw`."""
    given = {} if mano_raw is None else (
        {"right": mano_raw} if "v_template" in mano_raw else dict(mano_raw))
    return {s: given[s] if s in given else fake_mano_raw(seed, s) for s in sides}


def mano_model(raw: dict, side: str) -> ManoModel:
    """The ManoModel a clean (chumpy-free) raw MANO dict describes."""
    jr = raw["J_regressor"]
    kt = np.asarray(raw["kintree_table"]).astype(np.int64)
    kt[0, 0] = -1
    return ManoModel(
        v_template=np.asarray(raw["v_template"], np.float64),
        shapedirs=np.asarray(raw["shapedirs"], np.float64),
        posedirs=np.asarray(raw["posedirs"], np.float64),
        J_regressor=np.asarray(jr.toarray() if sp.issparse(jr) else jr, np.float64),
        weights=np.asarray(raw["weights"], np.float64), kintree_table=kt, parents=kt[0].copy(),
        faces=np.asarray(raw["f"]).astype(np.int64),
        hands_components=np.asarray(raw["hands_components"], np.float64),
        hands_mean=np.asarray(raw["hands_mean"], np.float64), side=side)


def pose(layer: ManoLayer, pose: np.ndarray, betas: np.ndarray, transl=None):
    """(vertices (778, 3), OpenPose joints (21, 3), MANO joints (16, 3)) in float64 [m]."""
    t = None if transl is None else torch.as_tensor(np.asarray(transl, np.float64))[None]
    out = layer(torch.as_tensor(np.asarray(pose, np.float64))[None],
                torch.as_tensor(np.asarray(betas, np.float64))[None], t)
    return out.vertices[0].numpy(), out.joints[0].numpy(), out.joints16[0].numpy()


def project(K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points [m] -> (N, 2) pixels."""
    uvw = pts @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def splat(uv: np.ndarray, shape: tuple[int, int], r: int = 4) -> np.ndarray:
    """A bool mask of ``shape`` with a (2r+1)^2 square at every pixel of ``uv``."""
    m = np.zeros(shape, bool)
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            u = np.round(uv[:, 0]).astype(int) + du
            v = np.round(uv[:, 1]).astype(int) + dv
            ok = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
            m[v[ok], u[ok]] = True
    return m


def background(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A smooth random (H, W, 3) uint8 image (JPEG-friendly)."""
    small = Image.fromarray(rng.integers(30, 220, size=(6, 8, 3), dtype=np.uint8))
    return np.array(small.resize((shape[1], shape[0]), Image.Resampling.BILINEAR))


def random_hand_pose(rng: np.random.Generator, scale: float = 0.3) -> np.ndarray:
    """(48,) axis-angle: a global rotation of up to pi and a mild articulation."""
    axis = rng.normal(size=3)
    g = axis / np.linalg.norm(axis) * rng.uniform(0.2, np.pi)
    return np.concatenate([g, rng.normal(scale=scale, size=45)])


def as_f32(a) -> np.ndarray:
    """Values as float32 would store them, back in float64 (so the truth matches the files)."""
    return np.asarray(a, np.float32).astype(np.float64)


def _split(root: Path, prefix: str, n: int, versions: int, layer, rng) -> dict:
    K_list, xyz_list, mano_list, scale_list, truth = [], [], [], [], {}
    (root / prefix / "rgb").mkdir(parents=True, exist_ok=True)
    if prefix == "training":
        (root / prefix / "mask").mkdir(parents=True, exist_ok=True)
    for a in range(n):
        f = rng.uniform(450.0, 550.0)
        K = np.array([[f, 0.0, 112.0 + rng.uniform(-3, 3)], [0.0, f, 112.0 + rng.uniform(-3, 3)],
                      [0.0, 0.0, 1.0]])
        theta, betas = random_hand_pose(rng), rng.normal(scale=0.8, size=10)
        v0, j0, _ = pose(layer, theta, betas)
        target = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03),
                           rng.uniform(0.5, 0.7)])
        t = target - j0[9]  # FreiHAND keeps no translation: xyz[9] fixes it
        verts, xyz = v0 + t, j0 + t
        uv = project(K, verts)
        mask = splat(uv, (SIZE, SIZE))
        uv_root = project(K, xyz[9:10])[0]
        K_list.append(K.tolist())
        xyz_list.append(xyz.tolist())
        mano_list.append([[*theta, *betas, *uv_root, f / xyz[9, 2]]])  # (1, 61)
        scale_list.append(float(np.linalg.norm(xyz[10] - xyz[9])))  # middle MCP->PIP bone
        if prefix == "training":
            Image.fromarray(mask.astype(np.uint8) * 255, "L").save(
                root / prefix / "mask" / f"{a:08d}.jpg", quality=95)
        for ver in range(versions):
            i = ver * n + a
            img = background(rng, (SIZE, SIZE))
            img[mask] = (205, 160, 130)
            Image.fromarray(img).save(root / prefix / "rgb" / f"{i:08d}.jpg", quality=95)
            truth[f"{i:08d}"] = {"annotation": a, "K": K, "vertices": verts, "joints": xyz,
                                 "theta": np.array(mano_list[-1][0]),
                                 "mask": mask if prefix == "training" else None}
    for name, data in (("K", K_list), ("xyz", xyz_list), ("mano", mano_list),
                       ("scale", scale_list)):
        (root / f"{prefix}_{name}.json").write_text(json.dumps(data))
    return truth


def build(root: Path, *, n_frames: int = 3, seed: int = 0, mano_raw: dict | None = None,
          n_eval: int = 2) -> dict:
    """Write the tree; returns {"train": {frame_id: truth}, "evaluation": {...}, "mano_raw":
    {"right": raw}}. A truth entry: annotation index, K (3, 3), vertices (778, 3) and joints
    (21, 3) [m] camera frame (OpenCV), theta (61,) as in the json, mask (224, 224) bool written
    before JPEG compression (None for evaluation)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    raws = mano_raws(mano_raw, seed)
    layer = ManoLayer(mano_model(raws["right"], "right"), flat_hand_mean=False,
                      fingertips="freihand")
    rng = np.random.default_rng(seed)
    return {"train": _split(root, "training", n_frames, VERSIONS, layer, rng),
            "evaluation": _split(root, "evaluation", n_eval, 1, layer, rng),
            "mano_raw": raws}
