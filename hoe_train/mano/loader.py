"""Load the MANO hand model (MANO_RIGHT.pkl / MANO_LEFT.pkl or an ``.npz``) without chumpy.

The official files are Python-2 pickles whose arrays are partly chumpy objects
(../shared/reference/formats.md, MANO section). chumpy does not import on Python 3.11 / numpy 2,
and a pickle can run arbitrary code, so :class:`_ManoUnpickler` resolves only a whitelist of
classes: numpy array / dtype / scalar reconstruction, scipy.sparse matrices (rebuilt from their
``data / indices / indptr`` state, never through scipy's own unpickling), and inert stand-ins for
every ``chumpy.*`` class that only keep their pickled state. Anything else raises
:class:`UnsafePickleError` naming the file and the class, before the class is even looked up.
A file that is not a usable MANO model (truncated, corrupt, a key of the wrong shape, a sparse
matrix declaring another shape, a template in millimetres, a side its name contradicts) raises
:class:`ManoFileError` naming the file and what was expected; a sparse matrix or ``.npz`` entry
is read only once its declared shape is the expected one.

The result is a :class:`ManoModel` of clean, validated float64 / int64 numpy arrays in MANO's own
frame and units (metres; the rest hand as MANO ships it) and MANO's 16-joint order
(0 wrist, 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb; see hoe_train.hand.topology).
"""

from __future__ import annotations

import hashlib
import io
import os
import pickletools
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from hoe_train.hand.topology import PARENTS
from hoe_train.untrusted import (
    PlainUnpickler,
    UnsafePickleError,
    read_npy_header,
)

__all__ = [
    "ManoFileError",
    "ManoModel",
    "UnsafePickleError",
    "KNOWN_MD5",
    "N_VERTS",
    "N_FACES",
    "N_JOINTS",
    "N_BETAS",
    "N_POSE_BASIS",
    "load_mano",
    "file_md5",
    "detect_side",
]

N_VERTS = 778
N_FACES = 1538
N_JOINTS = 16
N_BETAS = 10
N_POSE_BASIS = 9 * (N_JOINTS - 1)  # 135: (R_k - I) flattened for the 15 non-root joints

# md5 of the genuine MANO v1.2 files (formats.md). A file not listed here only gets a warning:
# converted / re-saved copies are legitimate, they are just not byte-identical.
KNOWN_MD5: dict[str, str] = {
    "fd5a9d35f914987cf1cc04ffe338caa1": "right",  # MANO_RIGHT.pkl v1.2
    "11aeaca8631aa20db964d4eba491e885": "left",  # MANO_LEFT.pkl v1.2
}


class ManoFileError(ValueError):
    """A file that is not a usable MANO model; ``path`` is the file, the message starts with it
    and says what was expected."""

    def __init__(self, path: str, message: str):
        super().__init__(f"{path}: {message}")
        self.path = path


def _text(e: BaseException) -> str:
    """``Type: message`` of an exception on one line (numpy's messages may span several)."""
    return f"{type(e).__name__}: {' '.join(str(e).split())}"


# ---------------------------------------------------------------------------------------------
# Whitelisted stand-ins
# ---------------------------------------------------------------------------------------------


class _ChumpyStub:
    """Inert stand-in for a chumpy class: keeps the pickled state, runs nothing.

    chumpy objects pickle their value in the state dict: ``Ch`` keeps it in ``x``;
    ``reordering.Select`` keeps ``a`` (another chumpy object or array), ``idxs`` and
    ``preferred_shape`` and means ``a.ravel()[idxs].reshape(preferred_shape)``.
    """

    _chumpy_name = "chumpy.?"

    def __new__(cls, *args, **kwargs):  # NEWOBJ passes the class's constructor args: ignore them
        obj = object.__new__(cls)
        obj._state = {}
        return obj

    def __init__(self, *args, **kwargs):  # REDUCE-style construction: nothing to run
        pass

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slotstate)
            merged: dict = {}
            for part in state:
                if isinstance(part, dict):
                    merged.update(part)
            state = merged
        self._state = dict(state) if isinstance(state, dict) else {"x": state}

    def to_array(self, depth: int = 0, shape: tuple[int, ...] | None = None) -> np.ndarray:
        """The value; ``shape``, where known, is the one the caller expects (a ``Ch``'s value
        is its ``x``, which may be a sparse matrix checked against it)."""
        if depth > 32:
            raise ValueError(f"{self._chumpy_name}: chumpy objects nested too deeply")
        s = self._state
        if "x" in s:
            return _to_array(s["x"], depth + 1, shape)
        if "a" in s and "idxs" in s:
            a = _to_array(s["a"], depth + 1)
            out = a.ravel()[np.asarray(_to_array(s["idxs"], depth + 1), dtype=np.int64).ravel()]
            pref = s.get("preferred_shape")
            if pref is not None:
                out = out.reshape(tuple(int(d) for d in np.asarray(pref).ravel()))
            return out
        if "a" in s and "axes" in s:  # reordering.transpose
            axes = s["axes"]
            axes = None if axes is None else tuple(int(d) for d in np.asarray(axes).ravel())
            return np.transpose(_to_array(s["a"], depth + 1), axes)
        if "a" in s and "newshape" in s:  # reordering.Reshape
            newshape = tuple(int(d) for d in np.asarray(s["newshape"]).ravel())
            return _to_array(s["a"], depth + 1).reshape(newshape)
        raise ValueError(
            f"cannot extract an array from {self._chumpy_name} (state keys {sorted(s)})"
        )


_CHUMPY_STUBS: dict[str, type] = {}


def _chumpy_stub(module: str, name: str) -> type:
    full = f"{module}.{name}"
    if full not in _CHUMPY_STUBS:
        _CHUMPY_STUBS[full] = type(name, (_ChumpyStub,), {"_chumpy_name": full})
    return _CHUMPY_STUBS[full]


class _SparseStub:
    """Stand-in for a scipy.sparse matrix: keeps the state, densified by :meth:`to_dense`."""

    _format = "csc"

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj._state = {}
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:
            merged: dict = {}
            for part in state:
                if isinstance(part, dict):
                    merged.update(part)
            state = merged
        if not isinstance(state, dict):
            raise ValueError(f"unexpected {self._format}_matrix pickle state {type(state)}")
        self._state = dict(state)

    def _part(self, name: str, a: Any, kinds: str, ndim: int = 1) -> np.ndarray:
        if not isinstance(a, np.ndarray) or a.dtype.kind not in kinds or a.ndim != ndim:
            raise ValueError(f"sparse {self._format} matrix: {name!r} is not a {ndim}-d "
                             f"{'integer' if kinds == 'iu' else 'numeric'} array")
        return a

    def to_dense(self, shape: tuple[int, ...] | None) -> np.ndarray:
        """The dense array, after its declared ``shape`` and the lengths and index ranges of
        its parts are checked (so nothing is allocated at a size only the file declares)."""
        fmt, s = self._format, self._state
        if shape is None or len(shape) != 2:
            raise ValueError(f"a sparse {fmt} matrix where only a dense array may be")
        declared = s.get("_shape", s.get("shape"))
        try:
            declared = tuple(int(d) for d in declared)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"sparse {fmt} matrix has no valid shape ({declared!r})") from None
        if declared != tuple(shape):
            raise ValueError(f"sparse {fmt} matrix declares shape {declared}, expected "
                             f"{tuple(shape)}")
        n_rows, n_cols = declared
        data = self._part("data", s.get("data"), "biuf", 3 if fmt == "bsr" else 1)
        if fmt == "coo":
            coords = s.get("coords", (s.get("row"), s.get("col")))
            if not isinstance(coords, tuple | list) or len(coords) != 2:
                raise ValueError("sparse coo matrix: no (row, col) coordinates")
            row, col = self._part("row", coords[0], "iu"), self._part("col", coords[1], "iu")
            if not len(row) == len(col) == len(data):
                raise ValueError(f"sparse coo matrix: row, col and data have lengths "
                                 f"{len(row)}, {len(col)}, {len(data)}")
            for name, idx, n in (("row", row, n_rows), ("col", col, n_cols)):
                if idx.size and (idx.min() < 0 or idx.max() >= n):
                    raise ValueError(f"sparse coo matrix: {name} indices outside [0, {n})")
            return sp.coo_matrix((data, (row, col)), shape=declared).toarray()
        indices = self._part("indices", s.get("indices"), "iu")
        indptr = self._part("indptr", s.get("indptr"), "iu")
        block = (1, 1) if fmt != "bsr" else data.shape[1:]
        if block[0] < 1 or block[1] < 1 or n_rows % block[0] or n_cols % block[1]:
            raise ValueError(f"sparse bsr matrix: blocks {block} do not tile {declared}")
        major, minor = (n_cols, n_rows) if fmt == "csc" else (n_rows // block[0],
                                                               n_cols // block[1])
        if len(indptr) != major + 1 or indptr[0] != 0 or (np.diff(indptr) < 0).any():
            raise ValueError(f"sparse {fmt} matrix: indptr is not {major + 1} nondecreasing "
                             "offsets from 0")
        if not indptr[-1] <= min(len(indices), len(data)):
            raise ValueError(f"sparse {fmt} matrix: indptr ends at {indptr[-1]} but there are "
                             f"{len(indices)} indices and {len(data)} values")
        if indices.size and (indices.min() < 0 or indices.max() >= minor):
            raise ValueError(f"sparse {fmt} matrix: indices outside [0, {minor})")
        return getattr(sp, f"{fmt}_matrix")((data, indices, indptr), shape=declared).toarray()


_SPARSE_STUBS = {
    f"{fmt}_{kind}": type(f"{fmt}_{kind}", (_SparseStub,), {"_format": fmt})
    for fmt in ("csc", "csr", "coo", "bsr")
    for kind in ("matrix", "array")
}


def _copyreg_reconstructor(cls, base, state):
    """copyreg._reconstructor restricted to ``base is object`` (no constructor is run)."""
    if base is not object:
        raise UnsafePickleError(f"copyreg._reconstructor with base {base!r} refused")
    obj = cls.__new__(cls)
    if state is not None:
        obj.__setstate__(state)
    return obj


class _ManoUnpickler(PlainUnpickler):
    """:class:`~hoe_train.untrusted.PlainUnpickler` (plain data, with its checks against forged
    dtypes and arrays allocated at a declared shape) widened by inert stand-ins for chumpy and
    scipy.sparse classes and ``copyreg._reconstructor`` restricted to ``base is object``."""

    def extra_global(self, module: str, name: str) -> Any | None:
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_stub(module, name)
        if (module == "scipy.sparse" or module.startswith("scipy.sparse.")) and (
            name in _SPARSE_STUBS
        ):
            return _SPARSE_STUBS[name]
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _copyreg_reconstructor
        return None


# ---------------------------------------------------------------------------------------------
# Conversion and validation
# ---------------------------------------------------------------------------------------------


def _to_array(x, depth: int = 0, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A pickled value as a numpy array; a sparse matrix only where the caller's ``shape`` is
    known (and its declared shape is that)."""
    if isinstance(x, _ChumpyStub):
        return x.to_array(depth, shape)
    if isinstance(x, _SparseStub):
        return x.to_dense(shape)
    return np.asarray(x)


@dataclass(frozen=True, eq=False)
class ManoModel:
    """A MANO hand model as clean numpy arrays (MANO's frame, metres, MANO 16-joint order).

    Attributes:
        v_template: (778, 3) float64, rest-pose vertices in metres.
        shapedirs: (778, 3, 10) float64, shape blend shapes (metres per unit beta).
        posedirs: (778, 3, 135) float64, pose-corrective blend shapes; column 9 (k - 1) + 3 i + j
            multiplies ``(R_k - I)[i, j]`` of joint k = 1..15.
        J_regressor: (16, 778) float64, dense; rest joints = J_regressor @ vertices.
        weights: (778, 16) float64 linear-blend skinning weights, rows sum to 1.
        kintree_table: (2, 16) int64; row 0 parents (root -1), row 1 joint ids 0..15.
        parents: (16,) int64, parents[0] = -1 (equal to hoe_train.hand.topology.PARENTS).
        faces: (1538, 3) int64 triangle vertex ids.
        hands_components: (45, 45) float64 PCA basis, rows are components:
            hand axis-angle (45,) = coeffs (n,) @ hands_components[:n] (+ hands_mean).
        hands_mean: (45,) float64 mean hand pose (axis-angle, radians, 15 joints x 3).
        side: "right" or "left".
        path: the file it came from (None when built in memory).
        md5: the md5 hex digest of that file (None when built in memory).
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    kintree_table: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray
    side: str
    path: str | None = None
    md5: str | None = None

    @property
    def rest_joints(self) -> np.ndarray:
        """(16, 3) float64 rest joints (metres) regressed from the template."""
        return self.J_regressor @ self.v_template


_FLOAT_KEYS: dict[str, tuple[int, ...]] = {
    "v_template": (N_VERTS, 3),
    "shapedirs": (N_VERTS, 3, N_BETAS),
    "posedirs": (N_VERTS, 3, N_POSE_BASIS),
    "J_regressor": (N_JOINTS, N_VERTS),
    "weights": (N_VERTS, N_JOINTS),
    "hands_components": (45, 45),
    "hands_mean": (45,),
}
_INT_KEYS: dict[str, tuple[int, ...]] = {"faces": (N_FACES, 3), "kintree_table": (2, N_JOINTS)}
# key in the file -> alternative names accepted (first found wins)
_ALIASES: dict[str, tuple[str, ...]] = {
    "faces": ("f", "faces"),
    "kintree_table": ("kintree_table",),
}
_EXPECTED_PICKLE = ("expected MANO_RIGHT.pkl / MANO_LEFT.pkl as MANO ships them: a Python-2 "
                    "pickle of a dict with keys " + ", ".join(
                        _ALIASES.get(k, (k,))[0] for k in (*_FLOAT_KEYS, *_INT_KEYS)))
# The longest side of the rest template's bounding box [m]: MANO's rest hand is about 0.19 m
# from the wrist to the middle fingertip (the fake model's 0.190 m, hoe_train.mano.fake); a
# factor of 3 or more either way is no hand in metres.
_SPAN_RANGE_M = (0.05, 0.5)


def _get(raw: dict, key: str, path: str):
    for name in _ALIASES.get(key, (key,)):
        if name in raw:
            return raw[name]
    keys = sorted(map(str, raw))
    shown = ", ".join(keys[:20]) + (", ..." if len(keys) > 20 else "")
    raise ManoFileError(path, f"MANO key {key!r} is missing (the file has {shown or 'none'})")


def _key_array(raw: dict, key: str, path: str, shape: tuple[int, ...]) -> np.ndarray:
    """The value of ``key`` as a numpy array; anything the stand-ins or numpy raise on a
    corrupt value becomes a ManoFileError naming the key."""
    value = _get(raw, key, path)
    try:
        return _to_array(value, shape=shape)
    except ValueError as e:
        raise ManoFileError(path, f"MANO key {key!r}: {' '.join(str(e).split())}") from None
    except Exception as e:  # corrupt state: IndexError, TypeError, MemoryError, ...
        raise ManoFileError(path, f"MANO key {key!r}: not an array ({_text(e)})") from None


def _float_array(raw: dict, key: str, path: str) -> np.ndarray:
    shape = _FLOAT_KEYS[key]
    arr = _key_array(raw, key, path, shape)
    if arr.dtype.kind not in "fiu":
        raise ManoFileError(path, f"MANO key {key!r} has dtype {arr.dtype}, expected a real "
                            "number")
    if arr.shape != shape:
        raise ManoFileError(path, f"MANO key {key!r} has shape {arr.shape}, expected {shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ManoFileError(path, f"MANO key {key!r} has non-finite values")
    return arr


def _int_array(raw: dict, key: str, path: str) -> np.ndarray:
    shape = _INT_KEYS[key]
    arr = _key_array(raw, key, path, shape)
    if arr.dtype.kind not in "iu" and not (
        arr.dtype.kind == "f" and np.isfinite(arr).all() and (arr == np.round(arr)).all()
        and (np.abs(arr) < 2.0**53).all()
    ):
        raise ManoFileError(path, f"MANO key {key!r} has dtype {arr.dtype}, expected integers")
    if arr.shape != shape:
        raise ManoFileError(path, f"MANO key {key!r} has shape {arr.shape}, expected {shape}")
    return np.ascontiguousarray(arr.astype(np.int64))


def _parents_from_kintree(kt: np.ndarray, path: str) -> np.ndarray:
    parents = kt[0].copy()
    # The root's parent is stored as uint32 4294967295 (or -1): normalise to -1.
    parents[0] = -1
    if not (kt[1] == np.arange(N_JOINTS)).all() or tuple(parents.tolist()) != PARENTS:
        raise ManoFileError(
            path, f"MANO key 'kintree_table' is not MANO's tree: parents {parents.tolist()}, "
            f"ids {kt[1].tolist()}, expected parents {list(PARENTS)}"
        )
    return parents


def _check_units(arrays: dict[str, np.ndarray], path: str) -> None:
    """The template must be a hand in metres, and no blend shape may move a vertex by more than
    the whole hand per unit coefficient (betas are about N(0, 1), (R - I) entries within 2)."""
    span = float(np.ptp(arrays["v_template"], axis=0).max())
    lo, hi = _SPAN_RANGE_M
    if not lo <= span <= hi:
        hint = next((f"; it is probably in {unit}, not metres" for unit, f in
                     (("millimetres", 1e3), ("centimetres", 1e2)) if lo <= span / f <= hi),
                    "; its unit is not metres")
        raise ManoFileError(path, f"MANO key 'v_template' is {span:.4g} long (the longest side of "
                            f"its bounding box), expected a hand of {lo} to {hi} m (MANO's rest "
                            f"hand is about 0.19 m){hint}")
    for key in ("shapedirs", "posedirs"):
        peak = float(np.abs(arrays[key]).max())
        if peak > span:
            raise ManoFileError(path, f"MANO key {key!r} moves a vertex by up to {peak:.4g} per "
                                f"unit coefficient, more than the whole template ({span:.4g} m): "
                                "it is not in the template's unit (metres)")


def detect_side(v_template: np.ndarray, J_regressor: np.ndarray) -> str:
    """Guess the side of a MANO template from its geometry: "right" or "left".

    The official files share one frame: the right template's fingers point along -x from the
    wrist (wrist joint at x ~ +0.096 m), and the left template is the right one mirrored in x.
    So the sign of (wrist x - mean x of the 15 finger joints) gives the side: > 0 right, < 0 left.
    This is a convention check on the files, not an intrinsic handedness test.
    """
    j = J_regressor @ v_template
    return "right" if j[0, 0] - j[1:, 0].mean() > 0 else "left"


def _side_from_name(path: str) -> str | None:
    name = Path(path).name.lower()
    has_r, has_l = "right" in name, "left" in name
    if has_r != has_l:
        return "right" if has_r else "left"
    return None


def file_md5(path: str | os.PathLike) -> str:
    """md5 hex digest of a file."""
    h = hashlib.md5()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _pickle_damage(data: bytes, err: Exception) -> str:
    """Where and how ``data`` fails to be a pickle, for the error message (the unpickler's own
    errors name no position). Walks the opcodes with pickletools, which builds nothing."""
    if not data:
        return "the file is empty"
    if data.startswith(b"PK\x03\x04"):
        return "it is a zip archive (an .npz copy? its name must end in .npz)"
    f = io.BytesIO(data)
    start = 0
    try:
        for _ in pickletools.genops(f):
            start = f.tell()
    except Exception as e:  # noqa: BLE001 - any malformed opcode or argument
        if any(w in str(e) for w in ("not enough data", "remain", "exhausted", "no newline")):
            where = "before its STOP opcode" if start >= len(data) else \
                f"inside the opcode at byte {start} (or that opcode's length is damaged)"
            return f"truncated at byte {len(data)}: the pickle stream ends {where}"
        return f"corrupt at byte {start}: {_text(e)}"
    return f"{_text(err)} while rebuilding its objects"


def _read_pickle(path: str, data: bytes) -> dict:
    try:
        raw = _ManoUnpickler(io.BytesIO(data), path).load()
    except UnsafePickleError as e:
        if str(e).startswith(path):
            raise
        raise UnsafePickleError(f"{path}: {e}") from None
    except Exception as e:  # corrupt bytes raise many types: UnpicklingError, EOFError,
        # UnicodeDecodeError, struct.error, and whatever the whitelisted calls raise on bad args
        raise ManoFileError(path, f"not a MANO pickle: {_pickle_damage(data, e)}; "
                            f"{_EXPECTED_PICKLE}") from None
    if not isinstance(raw, dict):
        raise ManoFileError(path, f"not a MANO pickle: it holds a {type(raw).__name__}; "
                            f"{_EXPECTED_PICKLE}")
    return raw


def _read_npz(path: str, data: bytes) -> dict:
    """The MANO entries of an ``.npz`` (others are not read), each read only after its
    ``.npy`` header declares the expected shape and a plain dtype."""
    expected = (f"expected a NumPy .npz archive of the MANO arrays (keys "
                f"{', '.join(_ALIASES.get(k, (k,))[0] for k in (*_FLOAT_KEYS, *_INT_KEYS))})")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        names = set(zf.namelist())
    except Exception as e:  # BadZipFile, struct.error, ...
        hint = " (it is a pickle: the official file's name must end in .pkl)" if \
            data.startswith(b"\x80") else ""
        raise ManoFileError(path, f"not a MANO .npz: {_text(e)}{hint}; {expected}") from None
    # every entry's name (so a missing key's error lists them), only the MANO ones read
    raw: dict = {n[:-4]: None for n in names if n.endswith(".npy")}
    with zf:
        for key, shape in (*_FLOAT_KEYS.items(), *_INT_KEYS.items()):
            name = next((n for n in _ALIASES.get(key, (key,)) if f"{n}.npy" in names), None)
            if name is None:
                continue  # reported as missing by _get
            try:
                with zf.open(f"{name}.npy") as fp:
                    got, _, dtype = read_npy_header(fp)
                if dtype.hasobject:
                    raise ValueError(f"dtype {dtype} holds Python objects (a pickle; refused)")
                if tuple(got) != shape:
                    raise ValueError(f"the .npy header declares shape {tuple(got)}, expected "
                                     f"{shape}")
                with zf.open(f"{name}.npy") as fp:
                    raw[name] = np.lib.format.read_array(fp, allow_pickle=False)
            except Exception as e:  # BadZipFile (CRC), zlib.error, EOFError, ValueError, ...
                raise ManoFileError(path, f"MANO key {key!r} ({name}.npy): {_text(e)}") from None
    return raw


def load_mano(
    path: str | os.PathLike,
    *,
    side: str | None = None,
    fix_left_shapedirs: bool = False,
    known_md5: dict[str, str] | None = None,
) -> ManoModel:
    """Load MANO_RIGHT.pkl / MANO_LEFT.pkl (official Python-2 pickle) or an ``.npz`` copy.

    Args:
        path: the file. ``.npz`` is read with ``allow_pickle=False`` and must hold the same keys
            (``f`` or ``faces``; J_regressor dense). Anything else is read as a pickle through the
            whitelist unpickler (encoding latin1); chumpy is never imported.
        side: "right" / "left". None: from the file name ("right" / "left" in it), else from the
            md5 table, else from the geometry (:func:`detect_side`, with a warning). Whichever
            names it must agree with the geometry: a left model saved as MANO_RIGHT.pkl is an
            error (rename the file; an explicit ``side`` that the geometry confirms overrides the
            name).
        fix_left_shapedirs: for left models, apply the usual fix ``shapedirs[:, 0, :] *= -1``
            (the official left file's x shape directions are not mirrored). Off by default so the
            model matches the raw file, as DexYCB was annotated without it.
        known_md5: md5 -> side table; default :data:`KNOWN_MD5`. An md5 not in it warns.

    Returns:
        ManoModel (metres, MANO frame).

    Raises:
        UnsafePickleError: the pickle references a class outside the whitelist (nothing of it runs).
        ManoFileError: (a ValueError) the file is not a usable MANO model: empty, truncated or
            corrupt; not a pickle of a dict (or not an npz); a key missing or of the wrong shape /
            dtype, non-finite, or a sparse matrix declaring another shape; a template not in
            metres (e.g. millimetres); its side (name, md5 table or ``side``) contradicting the
            geometry. The message names the file (and the key) and what was expected.
        ValueError: ``side`` is not "right" / "left".
        OSError: the file cannot be read.
    """
    path = os.fspath(path)
    if side is not None and side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    with open(path, "rb") as f:
        data = f.read()
    md5 = hashlib.md5(data).hexdigest()
    table = KNOWN_MD5 if known_md5 is None else known_md5
    raw = _read_npz(path, data) if path.lower().endswith(".npz") else _read_pickle(path, data)

    arrays = {k: _float_array(raw, k, path) for k in _FLOAT_KEYS}
    faces = _int_array(raw, "faces", path)
    if faces.min() < 0 or faces.max() >= N_VERTS:
        raise ManoFileError(path, f"MANO key 'faces' has vertex ids outside [0, {N_VERTS})")
    kt = _int_array(raw, "kintree_table", path)
    parents = _parents_from_kintree(kt, path)
    kt[0, 0] = -1
    _check_units(arrays, path)

    if md5 not in table:
        warnings.warn(
            f"{path}: md5 {md5} is not a known MANO file (known: {sorted(table) or 'none'}); "
            "loading it anyway",
            stacklevel=2,
        )
    for key, axis in (("weights", 1), ("J_regressor", 1)):
        sums = arrays[key].sum(axis=axis)
        if np.abs(sums - 1.0).max() > 1e-3:
            warnings.warn(
                f"{path}: MANO key {key!r} rows do not sum to 1 (max error "
                f"{np.abs(sums - 1.0).max():.3g})",
                stacklevel=2,
            )

    geometric = detect_side(arrays["v_template"], arrays["J_regressor"])
    looks = (f"the template is a {geometric} hand (its fingers point along "
             f"{'-' if geometric == 'right' else '+'}x from the wrist, as in "
             f"MANO_{geometric.upper()}.pkl)")
    named, listed = _side_from_name(path), table.get(md5)
    if side is not None:
        if side != geometric:
            raise ManoFileError(path, f"side={side!r} was given but {looks}")
    elif named is not None and named != geometric:
        raise ManoFileError(
            path, f"the file name says {named!r} but {looks}; loaded as {named} it would "
            f"mirror every hand. If it is the {geometric} model, rename it (e.g. "
            f"MANO_{geometric.upper()}{Path(path).suffix}) or pass side={geometric!r}"
        )
    elif listed is not None and listed != geometric:
        raise ManoFileError(path, f"md5 {md5} is listed as the {listed} model but {looks}")
    else:
        side = named or listed
        if side is None:
            warnings.warn(
                f"{path}: side not in the file name; guessed {geometric!r} from the geometry",
                stacklevel=2,
            )
            side = geometric

    if side == "left" and fix_left_shapedirs:
        arrays["shapedirs"][:, 0, :] *= -1.0

    return ManoModel(
        faces=faces, kintree_table=kt, parents=parents, side=side, path=path, md5=md5, **arrays
    )
