"""DexYCB parser: one frame per (sequence, camera, time step), camera frame (OpenCV), metres.

Layout (formats.md, "DexYCB"; ROOT is ``DEX_YCB_DIR``):

    SUBJECT/SEQUENCE/meta.yml     serials, num_frames, ycb_ids, ycb_grasp_ind, mano_sides,
                                  mano_calib, extrinsics
    SUBJECT/SEQUENCE/SERIAL/color_%06d.jpg    640 x 480 RGB
    SUBJECT/SEQUENCE/SERIAL/labels_%06d.npz   seg (480, 640) uint8 (0 background, 1-21 YCB id,
        255 hand); pose_y (n_obj, 3, 4) object [R | t] in this camera, one per ycb_ids entry;
        pose_m (1, 51) = 3 global rotation + 45 PCA coefficients (flat_hand_mean=False) +
        3 translation; joint_3d (1, 21, 3) [m] OpenPose order; joint_2d (1, 21, 2) [px].
        A frame without a hand has pose_m all 0 and the joints all -1: an object-only Frame.
    calibration/intrinsics/SERIAL_640x480.yml   color: {fx, fy, ppx, ppy}
    calibration/mano_CALIB/mano.yml             betas (10,)
    models/YCB_NAME/textured_simple.obj         object mesh [m], object frame

The grasped object is ``ycb_ids[ycb_grasp_ind]``; its visible mask is ``seg == id`` and the
hand's ``seg == 255``. The hand side is ``mano_sides[0]`` (DexYCB has left-hand sequences; it was
annotated with the raw MANO_LEFT, without the left shapedirs fix). Keypoint tips follow
manopth's vertex ids (``fingertips="dexycb"``).

Split: only "all" (every frame of every camera). The official s0-s3 splits select subjects,
cameras and sequences by index; they are not reproduced here. ``frame_step`` keeps every k-th
time step of each sequence.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import yaml

from ._io import checked_array as _checked
from ._io import read_image as _read_rgb
from .frame import Frame, FrameError, ManoParams, ObjectPose
from .registry import DatasetParser, register

__all__ = ["YCB_CLASSES", "DexYCB"]

# DexYCB's YCB ids (the values of ``ycb_ids`` and of ``seg``) -> model folder names.
YCB_CLASSES: dict[int, str] = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box",
    4: "005_tomato_soup_can", 5: "006_mustard_bottle", 6: "007_tuna_fish_can",
    7: "008_pudding_box", 8: "009_gelatin_box", 9: "010_potted_meat_can", 10: "011_banana",
    11: "019_pitcher_base", 12: "021_bleach_cleanser", 13: "024_bowl", 14: "025_mug",
    15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors", 18: "040_large_marker",
    19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}  # fmt: skip
HAND_LABEL = 255
_SHAPES = {"seg": (480, 640), "pose_m": (1, 51), "joint_3d": (1, 21, 3)}


def _yaml(frame_id: str, path: Path) -> dict:
    if not path.is_file():
        raise FrameError(frame_id, "file is missing", path=path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise FrameError(frame_id, f"cannot parse the YAML ({e})", path=path) from None
    if not isinstance(data, dict):
        raise FrameError(frame_id, f"expected a YAML mapping, got {type(data).__name__}",
                         path=path)
    return data


def _key(frame_id: str, path: Path, data: dict, key: str):
    if key not in data:
        raise FrameError(frame_id, "key is missing", path=path, key=key)
    return data[key]


def _int_list(frame_id: str, path: Path, data: dict, key: str) -> list[int]:
    v = _key(frame_id, path, data, key)
    if not (isinstance(v, list) and v and all(isinstance(x, int) for x in v)):
        raise FrameError(frame_id, f"expected a non-empty list of integers, got {v!r}",
                         path=path, key=key)
    return v


def _meta(frame_id: str, path: Path) -> dict:
    """A sequence's meta.yml, checked: serials (list of str), num_frames, ycb_ids, grasp, side."""
    raw = _yaml(frame_id, path)
    serials = _key(frame_id, path, raw, "serials")
    if not (isinstance(serials, list) and serials):
        raise FrameError(frame_id, f"expected a non-empty list of camera serials, got "
                         f"{serials!r}", path=path, key="serials")
    n = _key(frame_id, path, raw, "num_frames")
    if not (isinstance(n, int) and n >= 0):
        raise FrameError(frame_id, f"expected a count, got {n!r}", path=path, key="num_frames")
    ycb_ids = _int_list(frame_id, path, raw, "ycb_ids")
    bad = [i for i in ycb_ids if i not in YCB_CLASSES]
    if bad:
        raise FrameError(frame_id, f"unknown YCB ids {bad}; DexYCB uses 1..21", path=path,
                         key="ycb_ids")
    grasp = _key(frame_id, path, raw, "ycb_grasp_ind")
    if not (isinstance(grasp, int) and 0 <= grasp < len(ycb_ids)):
        raise FrameError(frame_id, f"expected an index into ycb_ids (0..{len(ycb_ids) - 1}), "
                         f"got {grasp!r}", path=path, key="ycb_grasp_ind")
    fields = {}
    for key, allowed in (("mano_sides", ("right", "left")), ("mano_calib", None)):
        v = _key(frame_id, path, raw, key)
        if not (isinstance(v, list) and len(v) >= 1 and isinstance(v[0], str)
                and (allowed is None or v[0] in allowed)):
            want = "a list holding 'right' or 'left'" if allowed else "a list of one name"
            raise FrameError(frame_id, f"expected {want}, got {v!r}", path=path, key=key)
        fields[key] = v[0]
    return {"serials": [str(s) for s in serials], "num_frames": n, "ycb_ids": ycb_ids,
            "grasp": grasp, "side": fields["mano_sides"], "calib": fields["mano_calib"]}


@register
class DexYCB(DatasetParser):
    """DexYCB (module docstring for the layout and conventions).

    Split: "all". Options: ``frame_step`` (k >= 1: every k-th time step of each sequence).
    Frame ids: ``"SUBJECT/SEQUENCE/SERIAL/%06d"``.
    """

    name = "dexycb"
    layout = ("ROOT/SUBJECT/SEQUENCE/meta.yml with ROOT/SUBJECT/SEQUENCE/SERIAL/"
              "labels_%06d.npz, ROOT/calibration/intrinsics/SERIAL_640x480.yml and "
              "ROOT/models/YCB_NAME/textured_simple.obj (the DEX_YCB_DIR folder)")
    splits = ("all",)

    def __init__(self, root: str | Path, *, split: str = "all", frame_step: int = 1):
        if not (isinstance(frame_step, int) and frame_step >= 1):
            raise ValueError(f"dexycb: frame_step must be an integer >= 1, got {frame_step!r}")
        self.frame_step = frame_step
        self._cache: dict[tuple, object] = {}
        super().__init__(root, split=split)

    def __getstate__(self):  # worker processes rebuild their own caches (meshes, YAML)
        return {**self.__dict__, "_cache": {}}

    def _sequences(self) -> list[Path]:
        return sorted(p.parent for p in self.root.glob("*/*/meta.yml"))

    def check_root(self) -> None:
        for rel in ("calibration/intrinsics", "models"):
            if not (self.root / rel).is_dir():
                raise self.root_error(f"no folder {rel}/ in {self.root}")
        if not self._sequences():
            raise self.root_error(f"no SUBJECT/SEQUENCE/meta.yml in {self.root}")

    def _cached(self, key: tuple, make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def frame_ids(self) -> list[str]:
        """Every SERIAL/time step of every sequence; reads only the meta.yml files."""
        ids = []
        for seq in self._sequences():
            rel = seq.relative_to(self.root).as_posix()
            meta = _meta(rel, seq / "meta.yml")
            for serial in meta["serials"]:
                ids += [f"{rel}/{serial}/{t:06d}"
                        for t in range(0, meta["num_frames"], self.frame_step)]
        return ids

    def _intrinsics(self, frame_id: str, serial: str) -> np.ndarray:
        path = self.root / "calibration" / "intrinsics" / f"{serial}_640x480.yml"
        color = _key(frame_id, path, _yaml(frame_id, path), "color")
        if not isinstance(color, dict):
            raise FrameError(frame_id, "expected a mapping of fx, fy, ppx, ppy", path=path,
                             key="color")
        v = [_key(frame_id, path, color, k) for k in ("fx", "fy", "ppx", "ppy")]
        fx, fy, px, py = _checked(frame_id, path, "color", v, (4,))
        return np.array([[fx, 0.0, px], [0.0, fy, py], [0.0, 0.0, 1.0]])

    def _betas(self, frame_id: str, calib: str) -> np.ndarray:
        path = self.root / "calibration" / f"mano_{calib}" / "mano.yml"
        betas = _key(frame_id, path, _yaml(frame_id, path), "betas")
        return _checked(frame_id, path, "betas", betas, (10,))

    def _mesh_points(self, frame_id: str, path: Path) -> np.ndarray:
        """(V, 3) [m] vertices of an object mesh (trimesh, imported on first use)."""
        if not path.is_file():
            raise FrameError(frame_id, "object mesh is missing", path=path)
        import trimesh

        try:
            mesh = trimesh.load(path, force="mesh", process=False, skip_materials=True)
            pts = np.asarray(mesh.vertices, dtype=np.float64)
        except Exception as e:  # trimesh raises many types on malformed files
            raise FrameError(frame_id, f"cannot load the mesh ({type(e).__name__}: {e})",
                             path=path) from None
        if pts.ndim != 2 or pts.shape[0] < 4 or not np.isfinite(pts).all():
            raise FrameError(frame_id, f"mesh needs >= 4 finite vertices, got {pts.shape}",
                             path=path)
        return pts

    def _labels(self, frame_id: str, path: Path) -> dict:
        if not path.is_file():
            raise FrameError(frame_id, "labels file is missing", path=path)
        keys = ("seg", "pose_y", "pose_m", "joint_3d")
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in keys if k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise FrameError(frame_id, f"cannot read the npz ({e})", path=path) from None
        for key in keys:
            if key not in out:
                raise FrameError(frame_id, "key is missing", path=path, key=key)
        return out

    def load(self, frame_id: str) -> Frame:
        """The frame ``SUBJECT/SEQUENCE/SERIAL/%06d``: image, K, MANO (PCA), object, masks."""
        parts = frame_id.split("/")
        if len(parts) != 4 or not (len(parts[3]) == 6 and parts[3].isdigit()):
            raise FrameError(frame_id, "expected a frame id SUBJECT/SEQUENCE/SERIAL/%06d")
        subject, seq, serial, t = parts[0], parts[1], parts[2], int(parts[3])
        seq_dir = self.root / subject / seq
        meta_path = seq_dir / "meta.yml"
        meta = self._cached(("meta", subject, seq), lambda: _meta(frame_id, meta_path))
        if serial not in meta["serials"]:
            raise FrameError(frame_id, f"camera {serial} is not in this sequence's serials",
                             path=meta_path, key="serials")
        if t >= meta["num_frames"]:
            raise FrameError(frame_id, f"time step {t} is beyond num_frames = "
                             f"{meta['num_frames']}", path=meta_path, key="num_frames")
        K = self._cached(("K", serial), lambda: self._intrinsics(frame_id, serial))

        cam = seq_dir / serial
        lab_path = cam / f"labels_{t:06d}.npz"
        lab = self._labels(frame_id, lab_path)
        seg = np.asarray(lab["seg"])
        if seg.dtype != np.uint8 or seg.shape != _SHAPES["seg"]:
            raise FrameError(frame_id, f"expected a uint8 {_SHAPES['seg']} label image, got "
                             f"{seg.dtype} {seg.shape}", path=lab_path, key="seg")
        image = _read_rgb(frame_id, cam / f"color_{t:06d}.jpg")
        if image.shape[:2] != seg.shape:
            raise FrameError(frame_id, f"image is {image.shape[:2]}, seg {seg.shape}",
                             path=cam / f"color_{t:06d}.jpg")

        ycb_id = meta["ycb_ids"][meta["grasp"]]
        pose_y = _checked(frame_id, lab_path, "pose_y", lab["pose_y"],
                          (len(meta["ycb_ids"]), 3, 4))[meta["grasp"]]
        mesh = self.root / "models" / YCB_CLASSES[ycb_id] / "textured_simple.obj"
        pts = self._cached(("mesh", ycb_id), lambda: self._mesh_points(frame_id, mesh))
        obj = ObjectPose(object_id=YCB_CLASSES[ycb_id], mesh_path=str(mesh),
                         rotation=pose_y[:, :3], translation=pose_y[:, 3], rest_points=pts)

        joints = _checked(frame_id, lab_path, "joint_3d", lab["joint_3d"], _SHAPES["joint_3d"])[0]
        pose_m = _checked(frame_id, lab_path, "pose_m", lab["pose_m"], _SHAPES["pose_m"])[0]
        hand = None
        if np.all(joints == -1):  # DexYCB's "no hand in this frame"
            joints = None
        else:
            betas = self._cached(("betas", meta["calib"]),
                                 lambda: self._betas(frame_id, meta["calib"]))
            hand = ManoParams(side=meta["side"], global_orient=pose_m[:3],
                              hand_pose=pose_m[3:48], betas=betas, transl=pose_m[48:51],
                              use_pca=True, flat_hand_mean=False)
        return Frame(frame_id=frame_id, image=image, K=K, hand=hand, joints_3d=joints,
                     object=obj, hand_mask=seg == HAND_LABEL, object_mask=seg == ycb_id,
                     fingertips="dexycb").validated()
