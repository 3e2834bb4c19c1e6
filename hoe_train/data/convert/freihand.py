"""FreiHAND (v2) parser: hand-only frames in the camera frame (OpenCV axes), metres.

Layout (ROOT is where ``training/`` and ``evaluation/`` branch off, e.g. ``FreiHAND_pub_v2/``;
formats.md, "FreiHAND"):

    training_K.json       (N, 3, 3) intrinsics [px]
    training_xyz.json     (N, 21, 3) keypoints, OpenPose order, camera frame [m]
    training_mano.json    (N, 1, 61): 48 pose axis-angle (3 global + 45 hand, relative to
                          ``hands_mean``, i.e. flat_hand_mean=False), 10 shape, 2 uv_root, 1 scale
    training_scale.json   (N,) metric length of a reference bone (not needed here)
    training/rgb/%08d.jpg 4 N images, 224 x 224, in four blocks of N "versions" (gs: green
                          screen, hom, sample, auto: background replaced); image i shows
                          annotation i % N (N = 32560 in the real set; taken from the json here)
    training/mask/%08d.jpg  N hand masks (JPEG, so thresholded at 128); image i uses mask i % N
    evaluation_{K,xyz,mano,scale}.json + evaluation/rgb/%08d.jpg: the "evaluation" split (one
                          version; its annotations are a separate release); no masks (as in
                          the toolkit's view_samples.py; the conversion summary counts them).

MANO gives no translation: ``transl=None`` and ``align_joint=9`` (the middle MCP), so the pipeline
translates the posed hand until its keypoint 9 lies on ``xyz[9]`` (formats.md: t = xyz[9] -
model_joint[9]). Keypoint tips follow FreiHAND's vertex ids (``fingertips="freihand"``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._io import checked_array as _checked
from ._io import read_image as _read_image
from .frame import DatasetRootError, Frame, FrameError, ManoParams
from .registry import DatasetParser, register

__all__ = ["FreiHAND", "VERSIONS"]

VERSIONS: tuple[str, ...] = ("gs", "hom", "sample", "auto")  # order of the image blocks
_TABLES = {"K": (3, 3), "xyz": (21, 3), "mano": (1, 61)}  # json name -> one entry's shape


@register
class FreiHAND(DatasetParser):
    """FreiHAND v2 (module docstring for the layout).

    Splits: "train" (files ``training_*``, 4 N frames) and "evaluation" (``evaluation_*``, N).
    Options: ``versions``, the training image versions to list (default all four, in
    :data:`VERSIONS`). Frame ids are the image numbers, ``"%08d"``.
    """

    name = "freihand"
    layout = ("ROOT/training_{K,xyz,mano}.json with ROOT/training/rgb/%08d.jpg and "
              "ROOT/training/mask/%08d.jpg (split train), or ROOT/evaluation_{K,xyz,mano}.json "
              "with ROOT/evaluation/rgb/%08d.jpg (split evaluation): the FreiHAND_pub_v2 folder")
    splits = ("train", "evaluation")

    def __init__(self, root: str | Path, *, split: str = "train",
                 versions: Sequence[str] = VERSIONS):
        bad = [v for v in versions if v not in VERSIONS]
        if bad or not versions:
            raise ValueError(f"freihand: versions must be a non-empty subset of {VERSIONS}, "
                             f"got {list(versions)}")
        self.versions = tuple(versions)
        self._cache: dict[str, object] = {}
        super().__init__(root, split=split)

    def __getstate__(self):  # worker processes reload the json tables themselves
        return {**self.__dict__, "_cache": {}}

    @property
    def _prefix(self) -> str:
        return "training" if self.split == "train" else "evaluation"

    def _json(self, table: str) -> Path:
        return self.root / f"{self._prefix}_{table}.json"

    def check_root(self) -> None:
        for table in _TABLES:
            if not self._json(table).is_file():
                raise self.root_error(f"no {self._json(table).name} in {self.root}")
        if not (self.root / self._prefix / "rgb").is_dir():
            raise self.root_error(f"no folder {self._prefix}/rgb/ in {self.root}")

    def _table(self, table: str):
        """The parsed json ``table``: one float64 array when regular, else the raw list."""
        if table not in self._cache:
            path = self._json(table)
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise DatasetRootError(f"freihand: cannot read {path} as JSON ({e})") from None
            if not isinstance(data, list):
                raise DatasetRootError(f"freihand: {path} must hold a list, one entry per "
                                       f"annotation, got {type(data).__name__}")
            try:  # the normal case: 2-3 MB of floats instead of ~2M Python objects
                data = np.asarray(data, dtype=np.float64)
            except (TypeError, ValueError):
                pass  # ragged: bad entries are reported per frame by _entry
            self._cache[table] = data
        return self._cache[table]

    def _n_annotations(self) -> int:
        return len(self._table("K"))

    def _entry(self, frame_id: str, table: str, i: int) -> np.ndarray:
        data, path = self._table(table), self._json(table)
        if i >= len(data):
            raise FrameError(frame_id, f"has {len(data)} entries, annotation {i} is missing",
                             path=path, key=f"[{i}]")
        return _checked(frame_id, path, f"[{i}]", data[i], _TABLES[table])

    def frame_ids(self) -> list[str]:
        n = self._n_annotations()
        if self.split == "evaluation":
            return [f"{i:08d}" for i in range(n)]
        return [f"{VERSIONS.index(v) * n + i:08d}" for v in self.versions for i in range(n)]

    def load(self, frame_id: str) -> Frame:
        """Frame ``frame_id`` (an image number): image, K, MANO (no transl), keypoints, mask."""
        n = self._n_annotations()
        n_images = n * (len(VERSIONS) if self.split == "train" else 1)
        if not (len(frame_id) == 8 and frame_id.isdigit() and int(frame_id) < n_images):
            raise FrameError(frame_id, f"not a FreiHAND {self.split} image number: expected 8 "
                             f"digits below {n_images:08d}")
        i = int(frame_id)
        a = i % n  # the annotation this image version shows
        image = _read_image(frame_id, self.root / self._prefix / "rgb" / f"{i:08d}.jpg", "RGB")
        K = self._entry(frame_id, "K", a)
        xyz = self._entry(frame_id, "xyz", a)
        theta = self._entry(frame_id, "mano", a)[0]
        mask = None
        if self.split == "train":
            path = self.root / "training" / "mask" / f"{a:08d}.jpg"
            gray = _read_image(frame_id, path, "L")
            if gray.shape != image.shape[:2]:
                raise FrameError(frame_id, f"mask is {gray.shape}, the image "
                                 f"{image.shape[:2]}", path=path)
            mask = gray >= 128
        hand = ManoParams(side="right", global_orient=theta[:3], hand_pose=theta[3:48],
                          betas=theta[48:58], transl=None, use_pca=False, flat_hand_mean=False,
                          align_joint=9)
        return Frame(frame_id=frame_id, image=image, K=K, hand=hand, joints_3d=xyz,
                     hand_mask=mask, fingertips="freihand").validated()
