"""GRAB parser (Taheri et al., ECCV 2020): MANO hand + object seen by a virtual camera.

Layout (ROOT is the unpacked GRAB folder; formats.md, "GRAB")::

    grab/s{1..10}/{object}_{intent}[_{n}].npz           one motion-capture sequence
    tools/object_meshes/contact_meshes/{object}.ply     object mesh, object frame, metres
    tools/subject_meshes/{gender}/s{n}_{rhand|lhand}.ply  the subject's MANO template (778 v)

A sequence ``.npz`` holds 0-d object arrays (what ``np.load(allow_pickle=True)[key].item()``
gives; read here by :func:`read_npz` through a whitelist unpickler, since a pickle can run code):
``framerate`` (120), ``n_frames`` T, ``rhand`` / ``lhand`` = {``params``: {``global_orient``
(T, 3), ``hand_pose`` (T, n_comps) PCA, ``transl`` (T, 3), ``fullpose`` (T, 45)}, ``vtemp``:
the template mesh path relative to ROOT (or a (778, 3) array)}, ``object`` = {``params``:
{``transl`` (T, 3), ``global_orient`` (T, 3)}, ``object_mesh``: path relative to ROOT},
``contact`` = {``object``: (T, N_obj) the body part touching each object vertex, 0 none}.
Everything is in GRAB's world frame (metres, z up: gravity along -z, option ``up``).

Conventions: GRAB's MANO is smplx's with the subject template, no betas and
flat_hand_mean=True; ``fullpose`` is the 15-joint axis-angle (``hand_pose`` PCA coefficients
are used only when ``fullpose`` is absent). GRAB poses object vertices as row vectors,
``v_world = v @ R + t`` with R = rodrigues(global_orient), so the object frame -> world
rotation is ``R^T``.

GRAB has no images. Each frame gets a virtual camera (DexYCB-like: fx = fy = 615 px, 640 x
480, principal point (320, 240); Frame.image is None so the pipeline renders): it looks along
the horizontal ``view_direction`` (world +y, as GRAB's own renderer sees the subject),
tilted down by ``elevation_deg`` (0: gravity is exactly +y in the image, as the paper's
physics assumes), at the hand-object centre from ``distance`` = 0.6 m. The centre is the
midpoint of the posed object-mesh centroid and the hand's template centroid shifted by
``transl`` (the hand's rotation about its wrist is left out: without the MANO model the
parser cannot place the wrist; the error, a few cm, only shifts the framing). World
quantities go through ``x_cam = R_cw x_world + t_cw``: the object pose exactly, the hand as
its world MANO parameters plus ``ManoParams.hand_to_camera = [R_cw | t_cw]``, which the
pipeline applies to the posed vertices and joints (exact whatever the wrist position).

Protocol (the paper's GRAB_rh50): the right hand, frames where it touches the object
(``contact.object`` holds a right-hand part id: 22 R_Hand or 41-55 its finger segments), one
every 50 frames: each maximal run of consecutive contact frames is sampled from its first
frame every ``frame_step`` frames. Options ``side``, ``frame_step``, ``require_contact``.
Sequences without any such frame are left out and listed in ``skipped`` with the reason.
Fingertips: "smplx" (GRAB has no keypoints; its MANO is smplx's).
"""

from __future__ import annotations

import functools
import logging
import os
import re
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hoe_train.untrusted import read_npy_header

from ._io import FileProblem as _Bad
from ._io import load_pickle
from .frame import Frame, FrameError, ManoParams, ObjectPose
from .registry import DatasetParser, register

__all__ = ["GRAB", "CONTACT_IDS", "GRABNET_SPLIT", "read_npz", "virtual_camera"]

_log = logging.getLogger(__name__)
# GRAB's contact labels (grab/tools/utils.py, contact_ids): the hand and its 15 finger segments.
CONTACT_IDS = {"right": (22, *range(41, 56)), "left": (21, *range(26, 41))}
# GrabNet's object split of GRAB; every other object is "train", "all" keeps every sequence.
GRABNET_SPLIT = {"test": ("mug", "wineglass", "camera", "binoculars", "fryingpan", "toothpaste"),
                 "val": ("apple", "toothbrush", "elephant", "hand")}
_SUBJECT = re.compile(r"s(\d+)")


def virtual_camera(centre, *, distance: float = 0.6, view_direction=(0.0, 1.0, 0.0),
                   up=(0.0, 0.0, 1.0), elevation_deg: float = 0.0) -> np.ndarray:
    """(4, 4) world -> camera [R_cw | t_cw] (OpenCV axes) of a camera looking at ``centre``.

    centre: (3,) [m] world point on the optical axis, ``distance`` [m] in front of the camera.
    view_direction: (3,) world direction the camera looks along, made horizontal (its ``up``
    component removed); ``elevation_deg`` tilts it down. up: (3,) world up (anti-gravity):
    the image's +y is the projection of -up, exactly -up at elevation 0.
    """
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    h = np.asarray(view_direction, dtype=np.float64)
    h = h - (h @ up) * up
    if np.linalg.norm(h) < 1e-9:
        raise ValueError(f"view_direction {view_direction} is parallel to up {up.tolist()}")
    h /= np.linalg.norm(h)
    e = np.deg2rad(elevation_deg)
    z = np.cos(e) * h - np.sin(e) * up  # optical axis
    y = -up - (-up @ z) * z  # image down: gravity, orthogonal to the axis
    y /= np.linalg.norm(y)
    R = np.stack([np.cross(y, z), y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ (np.asarray(centre, dtype=np.float64) - distance * z)
    return T


def _stat(path: Path) -> tuple[str, int, int]:
    st = os.stat(path)
    return str(path), st.st_mtime_ns, st.st_size


@functools.lru_cache(maxsize=8)
def _mesh_cached(path: str, mtime_ns: int, size: int) -> np.ndarray:
    import trimesh  # lazily: only needed once a frame is loaded

    v = np.asarray(trimesh.load(path, process=False, force="mesh").vertices, dtype=np.float64)
    v.setflags(write=False)
    return v


def _mesh(root: Path, seq: Path, key: str, rel) -> tuple[Path, np.ndarray]:
    if not isinstance(rel, str) or not rel:
        raise _Bad(seq, key, f"expected a mesh path relative to the GRAB root, got {rel!r}")
    path = root / rel
    if not path.is_file():
        raise _Bad(path, None, f"mesh named by {seq.name} {key} is missing")
    try:
        v = _mesh_cached(*_stat(path))
    except Exception as e:  # trimesh raises many types on a corrupt file
        raise _Bad(path, None, f"cannot read the mesh ({type(e).__name__}: {e})") from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.isfinite(v).all():
        raise _Bad(path, None, f"expected >= 4 finite 3D vertices, got {v.shape}")
    return path, v


def read_npz(path: Path, keys: tuple[str, ...]) -> dict:
    """``{key: z[key].item()}`` of a GRAB ``.npz``, as ``np.load(allow_pickle=True)`` reads it,
    but object arrays go through :func:`~._io.load_pickle` (numpy arrays and builtins only:
    a pickle can run code). Raises ``_Bad`` naming the file and key."""
    try:
        zf = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise _Bad(path, None, f"not a readable npz ({type(e).__name__}: {e})") from None
    out = {}
    with zf:
        names = set(zf.namelist())
        for key in keys:
            if f"{key}.npy" not in names:
                raise _Bad(path, key, "key is missing")
            try:
                with zf.open(f"{key}.npy") as fp:
                    _, _, dtype = read_npy_header(fp)
                    if dtype.hasobject:
                        a = load_pickle(fp.read(), f"npz entry {key!r}")
                    else:
                        a = np.lib.format.read_array(zf.open(f"{key}.npy"), allow_pickle=False)
                out[key] = a.item() if isinstance(a, np.ndarray) and a.ndim == 0 else a
            except Exception as e:  # corrupt bytes raise many types; unsafe pickles too
                raise _Bad(path, key, f"cannot read the entry ({type(e).__name__}: {e})") \
                    from None
    return out


def _field(d, path: Path, key: str, *names):
    for n in names:
        key = f"{key}.{n}"
        if not isinstance(d, dict) or n not in d:
            raise _Bad(path, key, "entry is missing")
        d = d[n]
    return d, key


def _series(d, path: Path, key: str, T: int, width: int | None, *names) -> np.ndarray:
    v, key = _field(d, path, key, *names)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise _Bad(path, key, "expected a numeric (T, k) array") from None
    if a.ndim != 2 or a.shape[0] != T or (width is not None and a.shape[1] != width):
        raise _Bad(path, key, f"expected shape ({T}, {width or 'k'}), got {a.shape}")
    return a


@functools.lru_cache(maxsize=4)
def _sequence_cached(path: str, mtime_ns: int, size: int, hand: str) -> dict:
    """The arrays of one sequence that frames need (shapes checked, values not)."""
    p = Path(path)
    z = read_npz(p, ("n_frames", hand, "object"))
    T = _frame_count(z["n_frames"], p)
    h, o = z[hand], z["object"]
    out = {"T": T,
           "global_orient": _series(h, p, hand, T, 3, "params", "global_orient"),
           "transl": _series(h, p, hand, T, 3, "params", "transl"),
           "vtemp": _field(h, p, hand, "vtemp"),
           "obj_orient": _series(o, p, "object", T, 3, "params", "global_orient"),
           "obj_transl": _series(o, p, "object", T, 3, "params", "transl"),
           "obj_mesh": _field(o, p, "object", "object_mesh")}
    if "fullpose" in h["params"]:
        out["pose"], out["pca"] = _series(h, p, hand, T, 45, "params", "fullpose"), False
    else:  # PCA coefficients, relative to the flat hand like fullpose
        out["pose"], out["pca"] = _series(h, p, hand, T, None, "params", "hand_pose"), True
    return out


def _frame_count(value, path: Path) -> int:
    try:
        T = int(value)
    except (TypeError, ValueError):
        raise _Bad(path, "n_frames", f"expected an integer frame count, got {value!r}") from None
    if T < 1:
        raise _Bad(path, "n_frames", f"expected a positive frame count, got {T}")
    return T


def _contact_frames(mask: np.ndarray, step: int) -> list[int]:
    """Each run of consecutive True frames, sampled from its start every ``step`` frames."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [f for a, b in zip(starts, stops, strict=True) for f in range(a, b, step)]


@register
class GRAB(DatasetParser):
    """GRAB, the paper's GRAB_rh50 protocol by default (module docstring).

    Splits: "all" (every sequence, the paper's test set), or GrabNet's object split "train",
    "val", "test". Options: ``side`` ("right"), ``frame_step`` (50), ``require_contact``
    (True), ``subjects`` (None: all, else e.g. (1, 2)), and the virtual camera's ``distance``
    (0.6 m), ``elevation_deg`` (0), ``view_direction`` ((0, 1, 0)), ``up`` ((0, 0, 1)),
    ``focal`` (615 px), ``image_size`` ((640, 480) px). Frame ids: ``s{n}/{sequence}/%05d``.
    """

    name = "grab"
    layout = ("ROOT/grab/s{N}/{object}_{intent}.npz with the meshes they name, "
              "ROOT/tools/object_meshes/contact_meshes/{object}.ply and "
              "ROOT/tools/subject_meshes/ (the unpacked GRAB folder holding grab/ and tools/)")
    splits = ("all", "train", "val", "test")

    def __init__(self, root: str | Path, *, split: str = "all", side: str = "right",
                 frame_step: int = 50, require_contact: bool = True,
                 subjects: tuple[int, ...] | None = None, distance: float = 0.6,
                 elevation_deg: float = 0.0, view_direction=(0.0, 1.0, 0.0),
                 up=(0.0, 0.0, 1.0), focal: float = 615.0,
                 image_size: tuple[int, int] = (640, 480)):
        if side not in CONTACT_IDS:
            raise ValueError(f"grab: side must be 'right' or 'left', got {side!r}")
        if frame_step < 1 or distance <= 0 or focal <= 0:
            raise ValueError(f"grab: frame_step >= 1, distance > 0 and focal > 0 needed, got "
                             f"{frame_step}, {distance}, {focal}")
        self.side, self.frame_step, self.require_contact = side, int(frame_step), require_contact
        self.subjects = None if subjects is None else {int(s) for s in subjects}
        self.camera = {"distance": float(distance), "elevation_deg": float(elevation_deg),
                       "view_direction": tuple(view_direction), "up": tuple(up)}
        virtual_camera(np.zeros(3), **self.camera)  # reject a bad view / up pair at once
        W, H = image_size
        self.K = np.array([[focal, 0.0, W / 2], [0.0, focal, H / 2], [0.0, 0.0, 1.0]])
        self.skipped: dict[str, str] = {}
        super().__init__(root, split=split)

    def check_root(self) -> None:
        if not self._sequences(any_split=True):
            who = "" if self.subjects is None else f" of subjects {sorted(self.subjects)}"
            raise self.root_error(f"no grab/s{{N}}/*.npz{who} in {self.root}")

    def _sequences(self, any_split: bool = False) -> list[Path]:
        base = self.root / "grab"
        if not base.is_dir():
            return []
        subs = [(int(m.group(1)), d) for d in base.iterdir()
                if (m := _SUBJECT.fullmatch(d.name)) and d.is_dir()]
        out = []
        for n, d in sorted(subs):
            if self.subjects is not None and n not in self.subjects:
                continue
            for f in sorted(d.glob("*.npz")):
                obj = f.stem.split("_")[0]
                split = next((k for k, v in GRABNET_SPLIT.items() if obj in v), "train")
                if any_split or self.split in ("all", split):
                    out.append(f)
        return out

    def _protocol(self) -> str:
        return f"GRAB_{self.side[0]}h{self.frame_step}"

    def frame_ids(self) -> list[str]:
        """The protocol's frames; reads each sequence's ``n_frames`` and ``contact`` once."""
        ids, self.skipped = [], {}
        for path in self._sequences():
            seq = f"{path.parent.name}/{path.stem}"
            try:
                z = read_npz(path, ("n_frames", "contact") if self.require_contact
                             else ("n_frames",))
                T = _frame_count(z["n_frames"], path)
                mask = np.ones(T, dtype=bool)
                if self.require_contact:
                    c, key = _field(z["contact"], path, "contact", "object")
                    c = np.asarray(c)
                    if c.ndim != 2 or c.shape[0] != T:
                        raise _Bad(path, key, f"expected shape ({T}, N_obj), got {c.shape}")
                    mask = np.isin(c, CONTACT_IDS[self.side]).any(axis=1)
            except _Bad as e:
                self.skipped[seq] = f"{e.path}: {e.key or ''}: {e}"
                continue
            frames = _contact_frames(mask, self.frame_step)
            if not frames:
                self.skipped[seq] = (f"no frame where the {self.side} hand touches the object "
                                     f"({self._protocol()} protocol keeps {self.side}-hand "
                                     "contact frames; require_contact=False keeps them all)")
                continue
            ids.extend(f"{seq}/{f:05d}" for f in frames)
        for what, why in self.skipped.items():
            _log.info("grab: skipped %s: %s", what, why)
        return ids

    def load(self, frame_id: str) -> Frame:
        """The frame: no image, the virtual K, world MANO + hand_to_camera, object (camera)."""
        parts = frame_id.split("/")
        if len(parts) != 3 or not _SUBJECT.fullmatch(parts[0]) or not parts[2].isdigit() \
                or ".." in parts or not parts[1]:
            raise FrameError(frame_id, "expected a frame id s{N}/{sequence}/%05d")
        path = self.root / "grab" / parts[0] / f"{parts[1]}.npz"
        try:
            return self._load(frame_id, path, int(parts[2]))
        except _Bad as e:
            raise FrameError(frame_id, str(e), path=e.path, key=e.key) from None

    def _load(self, frame_id: str, path: Path, f: int) -> Frame:
        if not path.is_file():
            raise _Bad(path, None, "sequence file is missing")
        hand = "rhand" if self.side == "right" else "lhand"
        seq = _sequence_cached(*_stat(path), hand)
        if not 0 <= f < seq["T"]:
            raise _Bad(path, "n_frames", f"frame {f} is outside the sequence's {seq['T']} frames")

        def at(name: str, key: str) -> np.ndarray:
            v = seq[name][f]
            if not np.isfinite(v).all():
                raise _Bad(path, key, f"holds NaN or infinite values at frame {f}")
            return v

        pose_key = "params.hand_pose" if seq["pca"] else "params.fullpose"
        go, tr = at("global_orient", f"{hand}.params.global_orient"), \
            at("transl", f"{hand}.params.transl")
        pose = at("pose", f"{hand}.{pose_key}")
        obj_rv = at("obj_orient", "object.params.global_orient")
        obj_t = at("obj_transl", "object.params.transl")
        vtemp, vkey = seq["vtemp"]
        if isinstance(vtemp, str):
            _, vtemp = _mesh(self.root, path, vkey, vtemp)
        vtemp = np.array(vtemp, dtype=np.float64)  # a copy: the cached mesh is read-only
        if vtemp.shape != (778, 3):
            raise _Bad(path, vkey, f"the hand template must have 778 vertices, got {vtemp.shape}")
        mesh_path, obj_v = _mesh(self.root, path, seq["obj_mesh"][1], seq["obj_mesh"][0])

        R_wo = Rotation.from_rotvec(obj_rv).as_matrix().T  # v @ R + t  =>  R^T v + t
        centre = 0.5 * (R_wo @ obj_v.mean(0) + obj_t + vtemp.mean(0) + tr)
        T_cw = virtual_camera(centre, **self.camera)
        R_cw, t_cw = T_cw[:3, :3], T_cw[:3, 3]
        return Frame(
            frame_id=frame_id, image=None, K=self.K.copy(),
            hand=ManoParams(side=self.side, global_orient=go, hand_pose=pose,
                            betas=np.zeros(0), transl=tr, use_pca=seq["pca"],
                            flat_hand_mean=True, v_template=vtemp, hand_to_camera=T_cw),
            object=ObjectPose(object_id=path.stem.split("_")[0], mesh_path=str(mesh_path),
                              rotation=R_cw @ R_wo, translation=R_cw @ obj_t + t_cw,
                              rest_points=obj_v.copy()),
            fingertips="smplx",
        ).validated()
