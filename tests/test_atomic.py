"""Atomic writes: a file appears complete or not at all."""

import pytest

from hoe_train.atomic import atomic_open, write_bytes, write_text


def test_writes_create_folders_and_replace_only_on_success(tmp_path):
    path = write_text(tmp_path / "a" / "b.txt", "one\r\ntwo")
    assert path.read_bytes() == b"one\r\ntwo"  # newlines as given
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(path, "w") as f:
            f.write("partial")
            raise RuntimeError("boom")
    assert path.read_bytes() == b"one\r\ntwo"  # the old content survives a failed write
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(tmp_path / "new.bin", "wb") as f:
            f.write(b"x")
            raise KeyboardInterrupt
    assert not (tmp_path / "new.bin").exists()
    assert write_bytes(tmp_path / "c.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert not list(tmp_path.rglob(".*.tmp"))


def test_bad_mode_is_named(tmp_path):
    with pytest.raises(ValueError, match="mode must be 'w' or 'wb', got 'a'"):
        with atomic_open(tmp_path / "x", "a"):
            pass
