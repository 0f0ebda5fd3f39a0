"""Atomic file writes: the one place where FuseLoc writes a temporary file beside the target and
moves it into place with `os.replace`, so that readers see the old file or the complete new one,
never half of one (and an interrupted write leaves the old file and no temporary behind).

Temporary names are hidden and end in `.tmp` (`.<name>.<pid>.<random>.tmp`), so folder listings
by suffix (`*.npz`, `*.arrow`) never see them. They are created by the writer (not pre-created
by mkstemp), so the final file gets the usual umask permissions.
"""
from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_output", "atomic_open", "write_bytes_atomic", "write_text_atomic", "create_exclusive"]


def _temp_beside(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path` (parents created) for a writer that takes a path
    (`pq.write_table`, `pa.OSFile`); on success it replaces `path`, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb", encoding: str | None = None,
                fsync: bool = True) -> Iterator[IO]:
    """Yield a file object (`mode` "wb" or "w") on a temporary beside `path`; on success it is
    flushed, fsynced (unless fsync=False) and replaces `path`; on error it is removed. A file
    object, not a name, so that e.g. `np.savez` does not append ".npz"."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes whole files: mode 'wb' or 'w', not {mode!r}")
    with atomic_output(path) as tmp, open(tmp, mode.replace("w", "x"), encoding=encoding) as f:
        yield f
        f.flush()
        if fsync:
            os.fsync(f.fileno())


def write_bytes_atomic(path: str | Path, data: bytes, fsync: bool = True) -> Path:
    """Write `data` to `path` atomically. Returns the path."""
    with atomic_open(path, "wb", fsync=fsync) as f:
        f.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str, encoding: str = "utf-8", fsync: bool = True) -> Path:
    """Write `text` to `path` atomically. Returns the path."""
    with atomic_open(path, "w", encoding=encoding, fsync=fsync) as f:
        f.write(text)
    return Path(path)


def create_exclusive(path: str | Path, data: bytes) -> bool:
    """Create `path` with the complete `data` only if it does not exist yet; False if it
    existed. link(2) fails on an existing target: an atomic "create if absent"."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_beside(path)
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)
