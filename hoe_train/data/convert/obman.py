"""ObMan parser (Hasson et al., CVPR 2019): synthetic right hands grasping ShapeNet objects.

Layout (ROOT is the ``obman`` folder; formats.md, "ObMan")::

    {train,val,test}/rgb/%08d.jpg     256 x 256 RGB
    {train,val,test}/segm/%08d.png    segmentation (below)
    {train,val,test}/meta/%08d.pkl    Python-2 pickle (latin1) of a dict:
        coords_3d (21, 3) [m] keypoints, OpenPose order; verts_3d (778, 3) [m] the posed MANO
        hand; side; hand_pose, pca_pose; class_id, sample_id (ShapeNet); obj_scale;
        affine_transform (4, 4) rigid [R | t] [m], scaled mesh -> ObMan's camera
    SHAPENET/{class_id}/{sample_id}/models/model_normalized.obj   (ShapeNetCore.v2, option)

Camera: K = [[480, 0, 128], [0, 480, 128], [0, 0, 1]] for every image; every 3D quantity is
in ObMan's camera frame, which reaches OpenCV's through cam_extr C = diag(1, -1, -1) (a
rotation): ``p_cv = C p`` for the keypoints and vertices, ``R_cv = C R`` and ``t_cv = C t``
for the object. The object frame is the ShapeNet model scaled by ``obj_scale``
(ObMan's loader applies ``affine_transform`` to ``obj_scale * vertices``), so
``rest_points = obj_scale * vertices``; note ``mesh_path`` is the unscaled ShapeNet file.

The hand is given posed (``Frame.hand_vertices``, ``hand=None``); ObMan was rendered with
manopth, so the tip convention is "manopth". ObMan renders right hands (MANO's right model);
a meta file with another ``side`` is refused, since a vertex-only Frame cannot say which MANO
model fits it (the pipeline takes such frames as right hands).

Segmentation (an assumption from ObMan's own loader, which reads the PNG with OpenCV, BGR):
the full-scene labels are in the blue channel (OpenCV's channel 0; green and red hold the
hand-only and object-only renders): right hand 22 and 24, object 100, anything else neither.

Objects: without the ShapeNet root (option ``shapenet``) an ObMan pose cannot give rest
points, so the frame has no object annotation (``object=None``; its mask is still read).

Pickles can run code: meta files (and GRAB's object arrays) go through :func:`load_pickle`,
which resolves numpy's array / dtype / scalar reconstruction and inert builtins only.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
from PIL import Image

from hoe_train.mano import UnsafePickleError

from ._io import FileProblem as _Bad
from ._io import load_pickle, numeric_array
from .frame import DatasetRootError, Frame, FrameError, ObjectPose
from .registry import DatasetParser, dataset_path, register

__all__ = ["CAM_EXTR", "CAM_INTR", "ObMan", "load_pickle"]

CAM_INTR = np.array([[480.0, 0.0, 128.0], [0.0, 480.0, 128.0], [0.0, 0.0, 1.0]])
CAM_EXTR = np.diag([1.0, -1.0, -1.0])  # ObMan camera -> OpenCV camera axes
_HAND_LABELS = (22, 24)  # right hand (ObMan's _get_segm); left would be 21, 23
_OBJECT_LABEL = 100
_SCENE_CHANNEL = 2  # RGB index of blue: OpenCV's channel 0
_IMAGE_SIZE = (256, 256)


def _arr(meta: dict, path: Path, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in meta:
        raise _Bad(path, key, "key is missing")
    return numeric_array(meta[key], path, key, shape)


def _text(meta: dict, path: Path, key: str) -> str:
    v = meta.get(key)
    if isinstance(v, bytes):
        v = v.decode("latin1")
    if not isinstance(v, str) or not v or "/" in v or v in (".", ".."):
        raise _Bad(path, key, f"expected a ShapeNet id string, got {v!r}")
    return v


def _read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise _Bad(path, None, "file is missing")
    try:
        with Image.open(path) as im:
            a = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as e:
        raise _Bad(path, None, f"cannot decode the image ({e})") from None
    if a.shape[:2] != _IMAGE_SIZE:
        raise _Bad(path, None, f"expected a 256 x 256 image, got {a.shape[1]} x {a.shape[0]}")
    return a


@functools.lru_cache(maxsize=64)
def _obj_vertices(path: str, mtime_ns: int, size: int) -> np.ndarray:
    """The ``v x y z`` lines of a Wavefront OBJ (faces, materials and textures are not needed)."""
    rows = []
    with open(path, encoding="latin1") as f:
        for line in f:
            if line.startswith("v "):
                rows.append(line.split()[1:4])
    v = np.asarray(rows, dtype=np.float64)
    v.setflags(write=False)
    return v


@register
class ObMan(DatasetParser):
    """ObMan (module docstring). Splits "train", "val", "test"; option ``shapenet`` (the
    ShapeNetCore.v2 folder holding ``{class_id}/{sample_id}/models/``). Frame ids:
    ``{split}/%08d``."""

    name = "obman"
    layout = ("ROOT/{split}/meta/%08d.pkl with ROOT/{split}/rgb/%08d.jpg and "
              "ROOT/{split}/segm/%08d.png (the obman folder holding train/, val/, test/)")
    splits = ("train", "val", "test")

    def __init__(self, root: str | Path, *, split: str = "train",
                 shapenet: str | Path | None = None):
        self.shapenet = dataset_path(shapenet)
        super().__init__(root, split=split)

    def check_root(self) -> None:
        for sub in ("meta", "rgb", "segm"):
            if not (self.root / self.split / sub).is_dir():
                raise self.root_error(f"no folder {self.split}/{sub}/ in {self.root}")
        if self.shapenet is not None and not self.shapenet.is_dir():
            raise DatasetRootError(f"obman: ShapeNet folder {self.shapenet} does not exist")

    def frame_ids(self) -> list[str]:
        """``{split}/%08d`` for every meta/%08d.pkl, in numeric order."""
        with os.scandir(self.root / self.split / "meta") as it:
            stems = [e.name[:-4] for e in it if e.name.endswith(".pkl") and e.name[:-4].isdigit()]
        return [f"{self.split}/{s}" for s in sorted(stems, key=int)]

    def load(self, frame_id: str) -> Frame:
        """The frame: image, K, posed hand vertices, keypoints, masks and (with ShapeNet) the
        object, all in OpenCV camera axes."""
        parts = frame_id.split("/")
        if len(parts) != 2 or parts[0] != self.split or not parts[1].isdigit():
            raise FrameError(frame_id, f"expected a frame id {self.split}/%08d")
        try:
            return self._load(frame_id, self.root / self.split, parts[1])
        except _Bad as e:
            raise FrameError(frame_id, str(e), path=e.path, key=e.key) from None

    def _load(self, frame_id: str, base: Path, stem: str) -> Frame:
        path = base / "meta" / f"{stem}.pkl"
        if not path.is_file():
            raise _Bad(path, None, "annotation file is missing")
        try:
            meta = load_pickle(path.read_bytes(), "meta pickle")
        except UnsafePickleError as e:
            raise _Bad(path, None, str(e)) from None
        except Exception as e:  # truncated / corrupt bytes raise many types
            raise _Bad(path, None, f"cannot unpickle ({type(e).__name__}: {e})") from None
        if not isinstance(meta, dict):
            raise _Bad(path, None, f"expected a pickled dict, got {type(meta).__name__}")
        side = meta.get("side")
        if side != "right":
            raise _Bad(path, "side", f"expected 'right' (ObMan's hands), got {side!r}")
        joints = _arr(meta, path, "coords_3d", (21, 3)) @ CAM_EXTR.T
        verts = _arr(meta, path, "verts_3d", (778, 3)) @ CAM_EXTR.T

        image = _read_image(base / "rgb" / f"{stem}.jpg")
        scene = _read_image(base / "segm" / f"{stem}.png")[..., _SCENE_CHANNEL]
        return Frame(
            frame_id=frame_id, image=image, K=CAM_INTR.copy(), hand=None, hand_vertices=verts,
            joints_3d=joints, object=None if self.shapenet is None else self._object(meta, path),
            hand_mask=np.isin(scene, _HAND_LABELS), object_mask=scene == _OBJECT_LABEL,
            fingertips="manopth",
        ).validated()

    def _object(self, meta: dict, path: Path) -> ObjectPose:
        cls, sample = _text(meta, path, "class_id"), _text(meta, path, "sample_id")
        A = _arr(meta, path, "affine_transform", (4, 4))
        scale = float(_arr(meta, path, "obj_scale", ()))
        if scale <= 0:
            raise _Bad(path, "obj_scale", f"expected a positive scale, got {scale}")
        R = A[:3, :3]
        if not np.allclose(A[3], (0, 0, 0, 1)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-4 \
                or np.linalg.det(R) < 0:
            raise _Bad(path, "affine_transform", "expected a rigid [R | t; 0 0 0 1] (the scale "
                       f"is obj_scale), got {A.tolist()}")
        mesh = self.shapenet / cls / sample / "models" / "model_normalized.obj"
        if not mesh.is_file():
            raise _Bad(mesh, None, "ShapeNet model is missing")
        try:
            st = os.stat(mesh)
            v = _obj_vertices(str(mesh), st.st_mtime_ns, st.st_size)
        except (OSError, ValueError) as e:
            raise _Bad(mesh, "v", f"cannot read the OBJ vertices ({e})") from None
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.isfinite(v).all():
            raise _Bad(mesh, "v", f"expected >= 4 finite vertices, got {v.shape}")
        return ObjectPose(object_id=f"{cls}/{sample}", mesh_path=str(mesh),
                          rotation=CAM_EXTR @ A[:3, :3], translation=CAM_EXTR @ A[:3, 3],
                          rest_points=scale * v)
