"""A tiny ObMan split in ObMan's real layout (hoe_train/data/convert/obman.py has the format).

    {root}/train/meta/%08d.pkl   a Python-2 style pickle: py2 ``str`` (BINSTRING) for every
                                 text and array buffer, ``numpy.core.multiarray`` globals, so
                                 only ``encoding='latin1'`` reads it back as ObMan's files are
    {root}/train/rgb/%08d.jpg    256 x 256
    {root}/train/segm/%08d.png   blue: the scene's labels (hand 22 / 24, object 100); green and
                                 red: hand-only and object-only renders (larger, to catch a
                                 wrong channel)
    {root}_shapenet/{class_id}/{sample_id}/models/model_normalized.obj

Every 3D value is stored in ObMan's camera (``cam_extr`` C = diag(1, -1, -1) away from
OpenCV's): verts_3d = C v, coords_3d = C j, affine_transform = [C R | C t] of the object frame,
which is the ShapeNet model scaled by ``obj_scale``. The ground truth is in OpenCV's camera.
"""

from __future__ import annotations

import io
import pickle
import struct
from pathlib import Path

import numpy as np
from fixture_grab import blob_mesh, posed, random_rotation, raw_for
from PIL import Image

C = np.diag([1.0, -1.0, -1.0])
SIZE = 256


class _Py2Pickler(pickle._Pickler):
    """Protocol 2 with every bytes / ASCII str written as a Python-2 ``str`` (BINSTRING)."""

    dispatch = dict(pickle._Pickler.dispatch)

    def _save_py2_str(self, obj):
        data = obj if isinstance(obj, bytes) else obj.encode("latin1")
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    def _save_text(self, obj):
        if obj.isascii():
            self._save_py2_str(obj)
        else:
            pickle._Pickler.save_str(self, obj)

    dispatch[bytes] = _save_py2_str
    dispatch[str] = _save_text


def dump_py2(obj) -> bytes:
    """``obj`` pickled the way Python 2 / numpy 1 wrote ObMan's meta files."""
    buf = io.BytesIO()
    _Py2Pickler(buf, protocol=2).dump(obj)
    return buf.getvalue().replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")


def _disk(cx, cy, r) -> np.ndarray:
    rows, cols = np.indices((SIZE, SIZE))
    return (cols - cx) ** 2 + (rows - cy) ** 2 <= r * r


def _segm(rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(segm RGB, hand mask, object mask): the hand partly behind the object."""
    hc, oc = rng.uniform(90, 120, size=2), rng.uniform(140, 170, size=2)
    hand_full, obj_full = _disk(*hc, 45), _disk(*oc, 40)
    obj = obj_full
    hand = hand_full & ~obj_full
    seg = np.zeros((SIZE, SIZE, 3), np.uint8)
    seg[..., 2][hand] = 22
    seg[..., 2][hand & (np.indices((SIZE, SIZE))[0] > hc[1] + 25)] = 24  # ObMan's second label
    seg[..., 2][obj] = 100
    seg[..., 2][:5] = 1  # some other body part: neither mask
    seg[..., 1][_disk(*hc, 60)] = 22  # hand-only render: the occluded hand too
    seg[..., 0][_disk(*oc, 55)] = 100  # object-only render
    return seg, hand, obj


def _write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A ShapeNet-style OBJ (6 decimals, materials, texture coordinates); returns v as read."""
    path.parent.mkdir(parents=True, exist_ok=True)
    vs = [" ".join(f"{x:.6f}" for x in row) for row in verts]
    lines = ["# ShapeNetCore.v2 style", "mtllib model_normalized.mtl", "o mesh"]
    lines += [f"v {s}" for s in vs] + ["vt 0.5 0.5", "usemtl material_0"]
    lines += [f"f {a + 1}/1 {b + 1}/1 {c + 1}/1" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return np.array([[float(x) for x in s.split()] for s in vs])


def build(root: Path, *, n_frames: int = 3, seed: int = 0, mano_raw=None,
          split: str = "train") -> dict:
    """Write ``n_frames`` frames of ``split`` under ``root`` (and the ShapeNet models beside it).

    Returns {"frames": {"train/%08d": gt}, "ids": [...], "shapenet": Path}; gt (OpenCV camera,
    metres): hand_vertices (778, 3), joints_3d (21, 3), object_rotation (3, 3),
    object_translation (3,), object_points (N, 3) the scaled model, object_id, hand_mask and
    object_mask (256, 256) bool, image (256, 256, 3) uint8 before JPEG.
    """
    rng = np.random.default_rng(seed)
    base, shapenet = root / split, root.parent / f"{root.name}_shapenet"
    for sub in ("meta", "rgb", "segm"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    raw = raw_for(mano_raw, "right")
    frames = {}
    for i in range(n_frames):
        stem = f"{i:08d}"
        pose = np.concatenate([rng.normal(scale=1.0, size=3), rng.normal(scale=0.3, size=45)])
        transl = np.array([0.0, 0.0, 0.5]) + rng.normal(scale=0.03, size=3)
        v, j = posed(raw, "right", pose, rng.normal(scale=0.5, size=(1, 10)), transl,
                     flat_hand_mean=False, fingertips="manopth")
        cls, sample = "02876657", f"{rng.integers(1 << 60):015x}"
        model = _write_obj(shapenet / cls / sample / "models" / "model_normalized.obj",
                           *blob_mesh(rng, radii=(0.3, 0.2, 0.45)))
        scale = float(rng.uniform(0.12, 0.25))
        R, t = random_rotation(rng), transl + rng.normal(scale=0.04, size=3)
        affine = np.eye(4)
        affine[:3, :3], affine[:3, 3] = C @ R, C @ t
        seg, hand_mask, obj_mask = _segm(rng)
        meta = {
            "coords_2d": rng.uniform(0, SIZE, size=(21, 2)).astype(np.float32),
            "coords_3d": (j[0] @ C).astype(np.float32), "verts_3d": (v[0] @ C).astype(np.float32),
            "hand_pose": pose[3:].astype(np.float32), "pca_pose": rng.normal(size=45),
            "side": "right", "class_id": cls, "sample_id": sample, "obj_scale": scale,
            "obj_path": f"/sequoia/data2/dataset/shapenet/ShapeNetCore.v2/{cls}/{sample}/"
                        "models/model_normalized.obj",
            "affine_transform": affine, "depth_min": 0.4, "depth_max": 0.7,
            "hand_depth_min": 0.45, "hand_depth_max": 0.55, "obj_depth_min": 0.4,
            "obj_depth_max": 0.6, "grasp_quality": 0.5, "grasp_epsilon": 0.1,
            "grasp_volume": 0.2, "shape": rng.normal(size=10), "trans": transl,
            "sh_coeffs": rng.normal(size=9), "bg_path": "/sequoia/lsun/bedroom/1.jpg",
        }
        (base / "meta" / f"{stem}.pkl").write_bytes(dump_py2(meta))
        image = (rng.uniform(0, 255) * np.ones((SIZE, SIZE, 3))
                 + np.linspace(0, 60, SIZE)[:, None, None]).clip(0, 255).astype(np.uint8)
        Image.fromarray(image).save(base / "rgb" / f"{stem}.jpg", quality=95)
        Image.fromarray(seg).save(base / "segm" / f"{stem}.png")
        frames[f"{split}/{stem}"] = {
            "hand_vertices": meta["verts_3d"].astype(np.float64) @ C,
            "joints_3d": meta["coords_3d"].astype(np.float64) @ C,
            "object_rotation": R, "object_translation": t, "object_points": scale * model,
            "object_id": f"{cls}/{sample}", "hand_mask": hand_mask, "object_mask": obj_mask,
            "image": image, "true_hand_vertices": v[0]}
    return {"frames": frames, "ids": list(frames), "shapenet": shapenet}
