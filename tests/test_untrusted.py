"""hoe_train.untrusted: the plain-data unpickler every outside pickle goes through (MANO, HO3D and
ObMan meta files, GRAB's object arrays) and the one .npy header reader."""

import io
import pickle

import numpy as np
import pytest

from hoe_train.untrusted import PlainUnpickler, UnsafePickleError, read_npy_header


def _load(data: bytes):
    return PlainUnpickler(io.BytesIO(data), "test.pkl").load()


class _ForgedDtype:
    """A float64 dtype whose pickled state claims object flags (what one flipped byte of an
    HO3D or ObMan meta file can make): numpy would read the array's bytes as pointers."""

    def __reduce__(self):
        return np.dtype, ("f8", False, True), (3, "<", None, None, None, -1, -1, 0x3F)


class _DeclaredArray:
    """An array the pickle asks numpy to allocate at a shape it declares (8 TiB here)."""

    def __reduce__(self):
        return np.ndarray, ((1 << 40,), "f8")


class _Exec:
    def __reduce__(self):
        return exec, ("open('owned', 'w')",)


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_plain_data_round_trips(protocol):
    data = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "s": "x", "n": np.int64(3),
            "t": (1.5, [np.zeros((0, 3))]), "set": {1, 2}}
    got = _load(pickle.dumps(data, protocol=protocol))
    assert got.keys() == data.keys() and got["s"] == "x" and got["n"] == 3
    np.testing.assert_array_equal(got["a"], data["a"])
    assert got["a"].dtype == np.float32 and got["t"][1][0].shape == (0, 3)


def test_classes_outside_the_whitelist_are_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UnsafePickleError,
                       match=r"test.pkl: refusing to load (__builtin__|builtins)\.exec"):
        _load(pickle.dumps(_Exec(), protocol=2))
    assert not (tmp_path / "owned").exists()


class _BigBytes:
    def __reduce__(self):
        return bytes, (1 << 40,)


def test_bytes_is_only_rebuilt_from_data():
    assert _load(pickle.dumps(b"", protocol=2)) == b""
    assert _load(pickle.dumps(b"\x00\xff", protocol=2)) == b"\x00\xff"
    with pytest.raises(UnsafePickleError, match=r"bytes\(int\) refused"):
        _load(pickle.dumps(_BigBytes(), protocol=2))


def test_a_forged_dtype_is_refused():
    data = pickle.dumps(_ForgedDtype(), protocol=2)
    with pytest.raises(pickle.UnpicklingError, match="corrupt numpy dtype state"):
        _load(data)
    assert _load(pickle.dumps(np.dtype("f8"), protocol=2)) == np.dtype("f8")


@pytest.mark.parametrize("protocol", [2, 4])
def test_an_array_at_a_declared_shape_is_refused(protocol):
    with pytest.raises(pickle.UnpicklingError, match="declared shape|ndarray.__new__"):
        _load(pickle.dumps(_DeclaredArray(), protocol=protocol))


@pytest.mark.parametrize("protocol", [0, 2])
def test_a_file_cut_inside_a_class_name_reads_as_truncated(protocol):
    """The pure-Python unpickler drops a line's last byte unseen: cut inside the GLOBAL
    ``numpy.core.multiarray\\n_reconstruct\\n``, the file must read as truncated, never as an
    unsafe pickle of a class called ``_reconst``."""
    data = pickle.dumps(np.arange(3.0), protocol=protocol)
    cut = data.index(b"_reconstruct") + 8
    with pytest.raises(pickle.UnpicklingError, match="truncated") as e:
        _load(data[:cut])
    assert not isinstance(e.value, UnsafePickleError)


def _npy(a) -> io.BytesIO:
    f = io.BytesIO()
    np.save(f, a)
    f.seek(0)
    return f


def test_npy_header_is_read_without_the_data():
    f = _npy(np.zeros((4, 5), dtype=np.float32))
    shape, fortran, dtype = read_npy_header(f)
    assert (shape, fortran, dtype) == ((4, 5), False, np.dtype(np.float32))
    assert len(f.read()) == 4 * 5 * 4  # left at the data


@pytest.mark.parametrize("damage, message", [
    (lambda b: b"PK\x03\x04" + b[4:], r"not a .npy file \(bad magic b'PK"),
    (lambda b: b[:6] + b"\x07\x00" + b[8:], r"bad .npy header \(format version \(7, 0\)"),
    (lambda b: b[:10] + b"{'descr': <f4" + b[23:], r"bad .npy header \("),
    (lambda b: b[:12], r"bad .npy header \("),
])
def test_damaged_npy_headers_are_value_errors(damage, message):
    raw = _npy(np.zeros(3, dtype=np.float32)).getvalue()
    with pytest.raises(ValueError, match=message):
        read_npy_header(io.BytesIO(damage(raw)))
