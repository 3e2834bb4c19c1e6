"""Reading files that may be damaged or hostile: a whitelisting unpickler and ``.npy`` headers.

The MANO loader and the dataset parsers (HO3D and ObMan meta pickles, GRAB's object arrays) read
pickles from outside the project, and the canonical reader and the MANO and GRAB ``.npz``
readers read ``.npy`` headers before any data. Both live here so that there is one whitelist
and one header reader to audit.

:class:`PlainUnpickler` is the pure-Python unpickler (``pickle._Unpickler``; the C one gives no
hook between opcodes) restricted to plain data: numpy arrays, dtypes and scalars, inert builtin
containers and ``_codecs.encode`` (how Python-2 pickles carry bytes). On top of the class
whitelist it refuses what a flipped byte can turn into memory unsafety or a huge allocation: a
numpy dtype whose pickled state forges its flags (numpy would then read plain bytes as object
pointers), and numpy arrays built at a shape the file declares rather than the way numpy
pickles them (from an empty array, then filled from a string of the data's own length).
"""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np

try:  # numpy >= 2
    from numpy._core import multiarray as _np_multiarray
    from numpy._core import numeric as _np_numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _np_multiarray
    from numpy.core import numeric as _np_numeric

__all__ = ["UnsafePickleError", "PlainUnpickler", "plain_pickle_global", "read_npy_header"]


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle referenced a class or function outside the whitelist (nothing of it ran)."""


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` as protocol-0/2 pickles of bytes use it: text codecs only."""
    if encoding.lower().replace("-", "").replace("_", "") not in ("latin1", "iso88591", "utf8"):
        raise UnsafePickleError(f"_codecs.encode with codec {encoding!r} refused")
    return obj.encode(encoding, errors)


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
def _bytes(*args):
    """``bytes`` as protocol-0/2 pickles of Python 3 use it (``bytes()`` for an empty buffer),
    never ``bytes(n)``, which would allocate n bytes the file only declares."""
    if args and not isinstance(args[0], (str, bytes)):
        raise UnsafePickleError(f"bytes({type(args[0]).__name__}) refused")
    return bytes(*args)


_BUILTINS = {"object": object, "set": set, "frozenset": frozenset, "slice": slice,
             "complex": complex, "bytes": _bytes}


def plain_pickle_global(module: str, name: str) -> Any | None:
    """The whitelisted global ``module.name`` of a pickle of plain data (numpy arrays, dtypes
    and scalars, inert builtin containers, ``_codecs.encode`` for Python-2 byte strings), or
    None."""
    if module in _NUMPY_MODULES:
        return _NUMPY_ALLOWED.get((module.rsplit(".", 1)[-1], name))
    if module in ("__builtin__", "builtins"):
        return _BUILTINS.get(name)
    if module == "_codecs" and name == "encode":
        return _codecs_encode
    return None


# flags of a dtype that make numpy treat an item as Python object pointers (NPY_ITEM_REFCOUNT,
# NPY_ITEM_IS_POINTER, NPY_NEEDS_INIT, NPY_NEEDS_PYAPI, NPY_USE_GETITEM, NPY_USE_SETITEM)
_DTYPE_REF_FLAGS = 0x01 | 0x04 | 0x08 | 0x10 | 0x20 | 0x40


def _check_dtype(d: np.dtype) -> None:
    """A dtype rebuilt from pickled state must have the flags and item size numpy gives that
    description itself: forged flags make numpy read plain bytes as object pointers."""
    if d.names is not None:
        ref = np.dtype(d.descr)
    else:
        ref = np.dtype(d.subdtype if d.subdtype is not None else d.str)
    if (d.flags ^ ref.flags) & _DTYPE_REF_FLAGS or (d.names is None and
                                                     d.itemsize != ref.itemsize):
        raise pickle.UnpicklingError(f"corrupt numpy dtype state for {ref} (flags {d.flags}, "
                                     f"item size {d.itemsize}; numpy's are {ref.flags}, "
                                     f"{ref.itemsize})")


_ARRAY_NEW = ("numpy.ndarray.__new__ called by the pickle; numpy pickles rebuild arrays from "
              "an empty one")


class PlainUnpickler(pickle._Unpickler):
    """Unpickles plain data only (module docstring); ``what`` names the file in the errors.

    Subclasses widen the whitelist through :meth:`extra_global` (the MANO loader's chumpy and
    scipy.sparse stand-ins). Raises :class:`UnsafePickleError` for a global outside it, and
    ``pickle.UnpicklingError`` (or the error of the damaged opcode) for corrupt data.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, what: str, *, encoding: str = "latin1"):
        super().__init__(file, encoding=encoding)
        self.what = what

    def extra_global(self, module: str, name: str) -> Any | None:
        """A global beyond the plain-data whitelist, or None (refused)."""
        return None

    def find_class(self, module: str, name: str) -> Any:
        found = plain_pickle_global(module, name)
        if found is None:
            found = self.extra_global(module, name)
        if found is None:
            raise UnsafePickleError(f"{self.what}: refusing to load {module}.{name} (not on the "
                                    "whitelist of plain data: numpy arrays, dtypes, scalars and "
                                    "builtin containers)")
        return found

    def _load_build(self):
        inst = self.stack[-2] if len(self.stack) >= 2 else None
        pickle._Unpickler.load_build(self)
        if isinstance(inst, np.dtype):
            _check_dtype(inst)

    def _load_reduce(self):
        if len(self.stack) >= 2:
            func, args = self.stack[-2], self.stack[-1]
            if func is np.ndarray or (func is _np_multiarray._reconstruct and not (
                    isinstance(args, tuple) and len(args) == 3 and
                    isinstance(args[1], tuple) and 0 in args[1])):
                raise pickle.UnpicklingError(f"numpy array built at a declared shape "
                                             f"({func.__name__}{args!r:.60}); numpy pickles "
                                             "rebuild arrays from an empty one")
        pickle._Unpickler.load_reduce(self)

    def _load_newobj(self):
        if len(self.stack) >= 2 and self.stack[-2] is np.ndarray:
            raise pickle.UnpicklingError(_ARRAY_NEW)
        pickle._Unpickler.load_newobj(self)

    def _load_newobj_ex(self):
        if len(self.stack) >= 3 and self.stack[-3] is np.ndarray:
            raise pickle.UnpicklingError(_ARRAY_NEW)
        pickle._Unpickler.load_newobj_ex(self)

    def _line(self) -> bytes:
        # The pure-Python unpickler drops a line's last byte unseen, so a file cut inside a
        # GLOBAL would reach find_class with a cut name and read as an unsafe pickle.
        line = self.readline()
        if not line.endswith(b"\n"):
            raise pickle.UnpicklingError("pickle data was truncated")
        return line[:-1]

    def _load_global(self):
        module, name = self._line().decode("utf-8"), self._line().decode("utf-8")
        self.append(self.find_class(module, name))

    def _load_inst(self):
        module, name = self._line().decode("ascii"), self._line().decode("ascii")
        self._instantiate(self.find_class(module, name), self.pop_mark())

    dispatch[pickle.GLOBAL[0]] = _load_global
    dispatch[pickle.INST[0]] = _load_inst
    dispatch[pickle.BUILD[0]] = _load_build
    dispatch[pickle.REDUCE[0]] = _load_reduce
    dispatch[pickle.NEWOBJ[0]] = _load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = _load_newobj_ex


_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0,
                (2, 0): np.lib.format.read_array_header_2_0}


def read_npy_header(fp) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) from the header of the ``.npy`` stream ``fp`` (versions
    1.0 and 2.0, which numpy writes for plain arrays), reading no data; ``fp`` is left at the
    data's first byte. Raises ValueError "not a .npy file (bad magic ...)" or "bad .npy header
    (...)" (numpy's parser also raises SyntaxError and tokenize.TokenError on damage)."""
    prefix = np.lib.format.MAGIC_PREFIX
    head = fp.read(len(prefix))
    if head != prefix:
        raise ValueError(f"not a .npy file (bad magic {head!r}, expected {prefix!r})")
    version = tuple(fp.read(2))
    if version not in _NPY_HEADERS:
        raise ValueError(f"bad .npy header (format version {version}, expected 1.0 or 2.0)")
    try:
        shape, fortran, dtype = _NPY_HEADERS[version](fp)
    except Exception as e:  # noqa: BLE001 - ValueError, SyntaxError, tokenize.TokenError
        raise ValueError(f"bad .npy header ({' '.join(str(e).split())})") from None
    return tuple(shape), bool(fortran), dtype
