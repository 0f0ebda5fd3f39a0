"""storage.atomic: the one atomic-write helper every writer uses."""
from __future__ import annotations

import os
import stat

import pytest

from fuseloc.storage.atomic import (
    atomic_open,
    atomic_output,
    create_exclusive,
    write_bytes_atomic,
    write_text_atomic,
)


def test_interrupted_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = write_text_atomic(tmp_path / "sub" / "a.txt", "old\n")  # parents are created
    assert path.read_text() == "old\n"
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(path, "w", encoding="utf-8") as f:
            f.write("half of the new")
            raise KeyboardInterrupt
    with pytest.raises(RuntimeError):
        with atomic_output(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer failed")
    assert path.read_text() == "old\n" and os.listdir(path.parent) == ["a.txt"]


def test_replace_and_permissions_follow_the_umask(tmp_path):
    path = tmp_path / "b.bin"
    write_bytes_atomic(path, b"1")
    write_bytes_atomic(path, b"22")
    assert path.read_bytes() == b"22" and os.listdir(tmp_path) == ["b.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600


def test_create_exclusive_never_overwrites(tmp_path):
    path = tmp_path / "v1.json"
    assert create_exclusive(path, b"first") is True
    assert create_exclusive(path, b"second") is False
    assert path.read_bytes() == b"first" and os.listdir(tmp_path) == ["v1.json"]


def test_atomic_open_refuses_partial_modes(tmp_path):
    with pytest.raises(ValueError, match="mode 'wb' or 'w'"):
        with atomic_open(tmp_path / "c", "ab"):
            pass
