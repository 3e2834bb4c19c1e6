"""Load the MANO hand model (MANO_RIGHT.pkl / MANO_LEFT.pkl or an ``.npz``) without chumpy.

The official files are Python-2 pickles whose arrays are partly chumpy objects
(../shared/reference/formats.md, MANO section). chumpy does not import on Python 3.11 / numpy 2,
and a pickle can run arbitrary code, so :class:`_ManoUnpickler` resolves only a whitelist of
classes: numpy array / dtype / scalar reconstruction, scipy.sparse matrices (rebuilt from their
``data / indices / indptr`` state, never through scipy's own unpickling), and inert stand-ins for
every ``chumpy.*`` class that only keep their pickled state. Anything else raises
:class:`UnsafePickleError` naming the file and the class, before the class is even looked up.

The result is a :class:`ManoModel` of clean, validated float64 / int64 numpy arrays in MANO's own
frame and units (metres; the rest hand as MANO ships it) and MANO's 16-joint order
(0 wrist, 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb; see hoe_train.hand.topology).
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from hoe_train.hand.topology import PARENTS

try:  # numpy >= 2
    from numpy._core import multiarray as _np_multiarray
    from numpy._core import numeric as _np_numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _np_multiarray
    from numpy.core import numeric as _np_numeric

__all__ = [
    "ManoModel",
    "plain_pickle_global",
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


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle referenced a class or function outside the loader's whitelist."""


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

    def to_array(self, depth: int = 0) -> np.ndarray:
        if depth > 32:
            raise ValueError(f"{self._chumpy_name}: chumpy objects nested too deeply")
        s = self._state
        if "x" in s:
            return _to_array(s["x"], depth + 1)
        if "a" in s and "idxs" in s:
            a = _to_array(s["a"], depth + 1)
            out = a.ravel()[np.asarray(_to_array(s["idxs"], depth + 1), dtype=np.int64).ravel()]
            shape = s.get("preferred_shape")
            if shape is not None:
                out = out.reshape(tuple(int(d) for d in np.asarray(shape).ravel()))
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
    """Stand-in for a scipy.sparse matrix: keeps the state, rebuilt by :meth:`to_sparse`."""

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

    def to_sparse(self):
        s = self._state
        shape = s.get("_shape", s.get("shape"))
        if shape is None:
            raise ValueError(f"{self._format}_matrix pickle has no shape")
        shape = tuple(int(d) for d in shape)
        fmt = self._format
        if fmt in ("csc", "csr", "bsr"):
            args = (_to_array(s["data"]), _to_array(s["indices"]), _to_array(s["indptr"]))
            return getattr(sp, f"{fmt}_matrix")(args, shape=shape)
        if fmt == "coo":
            row = s.get("row", s.get("coords", (None, None))[0])
            col = s.get("col", s.get("coords", (None, None))[1])
            return sp.coo_matrix((_to_array(s["data"]), (_to_array(row), _to_array(col))), shape)
        raise ValueError(f"unsupported sparse format {fmt}_matrix in a MANO pickle")


_SPARSE_STUBS = {
    f"{fmt}_{kind}": type(f"{fmt}_{kind}", (_SparseStub,), {"_format": fmt})
    for fmt in ("csc", "csr", "coo", "bsr")
    for kind in ("matrix", "array")
}


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` as protocol-0/2 pickles of bytes use it: text codecs only."""
    if encoding.lower().replace("-", "").replace("_", "") not in ("latin1", "iso88591", "utf8"):
        raise UnsafePickleError(f"_codecs.encode with codec {encoding!r} refused")
    return obj.encode(encoding, errors)


def _copyreg_reconstructor(cls, base, state):
    """copyreg._reconstructor restricted to ``base is object`` (no constructor is run)."""
    if base is not object:
        raise UnsafePickleError(f"copyreg._reconstructor with base {base!r} refused")
    obj = cls.__new__(cls)
    if state is not None:
        obj.__setstate__(state)
    return obj


_NUMPY_MODULES = (
    "numpy.core.multiarray",
    "numpy._core.multiarray",
    "numpy.core.numeric",
    "numpy._core.numeric",
    "numpy",
)
_NUMPY_ALLOWED = {
    ("multiarray", "_reconstruct"): _np_multiarray._reconstruct,
    ("multiarray", "scalar"): _np_multiarray.scalar,
    ("numeric", "_frombuffer"): _np_numeric._frombuffer,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}


_BUILTINS = {"object": object, "set": set, "frozenset": frozenset, "slice": slice,
             "complex": complex}


def plain_pickle_global(module: str, name: str) -> Any | None:
    """The whitelisted global ``module.name`` of a pickle of plain data (numpy arrays, dtypes
    and scalars, inert builtin containers, ``_codecs.encode`` for Python-2 byte strings), or
    None. Shared by the MANO loader and the dataset readers' unpicklers, so there is one
    whitelist to audit."""
    if module in _NUMPY_MODULES:
        return _NUMPY_ALLOWED.get((module.rsplit(".", 1)[-1], name))
    if module in ("__builtin__", "builtins"):
        return _BUILTINS.get(name)
    if module == "_codecs" and name == "encode":
        return _codecs_encode
    return None


class _ManoUnpickler(pickle.Unpickler):
    """Unpickler resolving only whitelisted globals (see the module docstring)."""

    def __init__(self, file, path: str):
        super().__init__(file, encoding="latin1")
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        plain = plain_pickle_global(module, name)
        if plain is not None:
            return plain
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_stub(module, name)
        elif (module == "scipy.sparse" or module.startswith("scipy.sparse.")) and (
            name in _SPARSE_STUBS
        ):
            return _SPARSE_STUBS[name]
        elif module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _copyreg_reconstructor
        raise UnsafePickleError(
            f"{self._path}: refusing to load {module}.{name} (not on the MANO pickle whitelist)"
        )


# ---------------------------------------------------------------------------------------------
# Conversion and validation
# ---------------------------------------------------------------------------------------------


def _to_array(x, depth: int = 0) -> np.ndarray:
    if isinstance(x, _ChumpyStub):
        return x.to_array(depth)
    if isinstance(x, _SparseStub):
        return x.to_sparse().toarray()
    if sp.issparse(x):
        return x.toarray()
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
# key in the file -> alternative names accepted (first found wins)
_ALIASES: dict[str, tuple[str, ...]] = {
    "faces": ("f", "faces"),
    "kintree_table": ("kintree_table",),
}


def _get(raw: dict, key: str, path: str):
    for name in _ALIASES.get(key, (key,)):
        if name in raw:
            return raw[name]
    raise ValueError(f"{path}: MANO key {key!r} is missing")


def _float_array(raw: dict, key: str, path: str) -> np.ndarray:
    try:
        arr = _to_array(_get(raw, key, path))
    except ValueError as e:
        if "is missing" in str(e):
            raise
        raise ValueError(f"{path}: MANO key {key!r}: {e}") from e
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{path}: MANO key {key!r} has dtype {arr.dtype}, expected a real number")
    shape = _FLOAT_KEYS[key]
    if arr.shape != shape:
        raise ValueError(f"{path}: MANO key {key!r} has shape {arr.shape}, expected {shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: MANO key {key!r} has non-finite values")
    return arr


def _int_array(raw: dict, key: str, path: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = _to_array(_get(raw, key, path))
    if arr.dtype.kind not in "iu" and not (
        arr.dtype.kind == "f" and np.isfinite(arr).all() and (arr == np.round(arr)).all()
    ):
        raise ValueError(f"{path}: MANO key {key!r} has dtype {arr.dtype}, expected integers")
    if arr.shape != shape:
        raise ValueError(f"{path}: MANO key {key!r} has shape {arr.shape}, expected {shape}")
    return np.ascontiguousarray(arr.astype(np.int64))


def _parents_from_kintree(kt: np.ndarray, path: str) -> np.ndarray:
    parents = kt[0].copy()
    # The root's parent is stored as uint32 4294967295 (or -1): normalise to -1.
    parents[0] = -1
    if not (kt[1] == np.arange(N_JOINTS)).all() or tuple(parents.tolist()) != PARENTS:
        raise ValueError(
            f"{path}: MANO key 'kintree_table' is not MANO's tree: parents {parents.tolist()}, "
            f"ids {kt[1].tolist()}, expected parents {list(PARENTS)}"
        )
    return parents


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


def _read_raw(path: str, data: bytes) -> dict:
    if path.lower().endswith(".npz"):
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    raw = _ManoUnpickler(io.BytesIO(data), path).load()
    if isinstance(raw, _ChumpyStub) or not isinstance(raw, dict):
        raise ValueError(f"{path}: a MANO pickle holds a dict, got {type(raw).__name__}")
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
            md5 table, else from the geometry (:func:`detect_side`, with a warning). Given
            explicitly, it must agree with the geometry or a ValueError is raised; a side taken
            from the file name that disagrees with the geometry only warns.
        fix_left_shapedirs: for left models, apply the usual fix ``shapedirs[:, 0, :] *= -1``
            (the official left file's x shape directions are not mirrored). Off by default so the
            model matches the raw file, as DexYCB was annotated without it.
        known_md5: md5 -> side table; default :data:`KNOWN_MD5`. An md5 not in it warns.

    Returns:
        ManoModel (metres, MANO frame).

    Raises:
        UnsafePickleError: the pickle references a class outside the whitelist (nothing of it runs).
        ValueError: a key is missing, has the wrong shape / dtype or non-finite values (the
            message names the file and the key), or ``side`` contradicts the geometry.
    """
    path = os.fspath(path)
    if side is not None and side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    with open(path, "rb") as f:
        data = f.read()
    md5 = hashlib.md5(data).hexdigest()
    table = KNOWN_MD5 if known_md5 is None else known_md5
    if md5 not in table:
        warnings.warn(
            f"{path}: md5 {md5} is not a known MANO file (known: {sorted(table) or 'none'}); "
            "loading it anyway",
            stacklevel=2,
        )
    raw = _read_raw(path, data)

    arrays = {k: _float_array(raw, k, path) for k in _FLOAT_KEYS}
    faces = _int_array(raw, "faces", path, (N_FACES, 3))
    if faces.min() < 0 or faces.max() >= N_VERTS:
        raise ValueError(f"{path}: MANO key 'faces' has vertex ids outside [0, {N_VERTS})")
    kt = _to_array(_get(raw, "kintree_table", path))
    if kt.shape != (2, N_JOINTS) or kt.dtype.kind not in "iuf":
        raise ValueError(
            f"{path}: MANO key 'kintree_table' has shape {kt.shape} / dtype {kt.dtype}, "
            f"expected (2, {N_JOINTS}) integers"
        )
    kt = kt.astype(np.int64)
    parents = _parents_from_kintree(kt, path)
    kt[0, 0] = -1

    for key, axis in (("weights", 1), ("J_regressor", 1)):
        sums = arrays[key].sum(axis=axis)
        if np.abs(sums - 1.0).max() > 1e-3:
            warnings.warn(
                f"{path}: MANO key {key!r} rows do not sum to 1 (max error "
                f"{np.abs(sums - 1.0).max():.3g})",
                stacklevel=2,
            )

    geometric = detect_side(arrays["v_template"], arrays["J_regressor"])
    if side is not None:
        if side != geometric:
            raise ValueError(
                f"{path}: side={side!r} was given but the template looks like a {geometric} hand "
                "(wrist-to-finger direction along x)"
            )
    else:
        side = _side_from_name(path) or table.get(md5)
        if side is None:
            warnings.warn(
                f"{path}: side not in the file name; guessed {geometric!r} from the geometry",
                stacklevel=2,
            )
            side = geometric
        elif side != geometric:
            warnings.warn(
                f"{path}: the file name says {side!r} but the template looks like a {geometric} "
                "hand; using the file name",
                stacklevel=2,
            )

    if side == "left" and fix_left_shapedirs:
        arrays["shapedirs"][:, 0, :] *= -1.0

    return ManoModel(
        faces=faces, kintree_table=kt, parents=parents, side=side, path=path, md5=md5, **arrays
    )
