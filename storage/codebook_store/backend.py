"""Where a codebook store lives: a local folder or an fsspec URL, behind one small interface.

The store needs only a handful of operations besides Zarr's own chunk I/O: read/write small JSON
files atomically, create a file only if it does not exist (the publish step), list a folder,
delete, and share one chunk file between two versions. Local folders use POSIX guarantees
(`os.replace`, `os.link`); fsspec URLs (`memory://`, `s3://`, `file://`) use single-object
writes, which object stores make visible atomically, and server-side copies instead of links.
"""
from __future__ import annotations

import os
import shutil
from abc import ABC, abstractmethod
from pathlib import Path

import zarr

from ..atomic import create_exclusive, write_bytes_atomic


class Root(ABC):
    """The store's root; every `rel` argument is a '/'-separated path relative to it."""

    url: str

    @abstractmethod
    def read_bytes(self, rel: str) -> bytes | None:
        """The file's content, or None when it does not exist."""

    @abstractmethod
    def write_atomic(self, rel: str, data: bytes) -> None:
        """Readers see the old content or all of `data`, never a part."""

    @abstractmethod
    def create_exclusive(self, rel: str, data: bytes) -> bool:
        """Write `data` only if `rel` does not exist yet (atomically); False if it existed."""

    @abstractmethod
    def list(self, rel: str) -> list[str]:
        """Names (not paths) in folder `rel`, sorted; [] when it does not exist."""

    @abstractmethod
    def exists(self, rel: str) -> bool: ...

    @abstractmethod
    def file_sizes(self, rel: str) -> dict[str, int]:
        """{path relative to `rel`: size in bytes} of every file below folder `rel` (one
        recursive listing; {} when it does not exist)."""

    @abstractmethod
    def remove_file(self, rel: str) -> None:
        """Delete one file; a missing file is not an error."""

    @abstractmethod
    def remove_tree(self, rel: str) -> None:
        """Delete a folder and everything below it; a missing folder is not an error."""

    @abstractmethod
    def share_file(self, src: str, dst: str) -> None:
        """Make `dst` hold the same bytes as `src` without sending them through this process."""

    @abstractmethod
    def unshare(self, rel: str) -> None:
        """Called before a shared chunk is rewritten, so the other version's copy stays as is."""

    @abstractmethod
    def zarr_store(self, rel: str, read_only: bool) -> zarr.abc.store.Store: ...

    @property
    @abstractmethod
    def supports_links(self) -> bool:
        """True when `share_file` costs no data copy (hard links)."""


class LocalRoot(Root):
    def __init__(self, path: str | Path):
        self.path = Path(path).expanduser().absolute()
        self.url = str(self.path)

    def _p(self, rel: str) -> Path:
        return self.path / rel

    def read_bytes(self, rel):
        try:
            return self._p(rel).read_bytes()
        except FileNotFoundError:
            return None

    def write_atomic(self, rel, data):
        write_bytes_atomic(self._p(rel), data)

    def create_exclusive(self, rel, data):
        return create_exclusive(self._p(rel), data)

    def list(self, rel):
        try:
            return sorted(n for n in os.listdir(self._p(rel)) if not n.startswith("."))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def exists(self, rel):
        return self._p(rel).exists()

    def file_sizes(self, rel):
        top = self._p(rel)
        out = {}
        for folder, _, files in os.walk(top):
            for f in files:
                p = os.path.join(folder, f)
                try:
                    out[os.path.relpath(p, top).replace(os.sep, "/")] = os.stat(p).st_size
                except FileNotFoundError:  # removed meanwhile
                    continue
        return out

    def remove_file(self, rel):
        self._p(rel).unlink(missing_ok=True)

    def remove_tree(self, rel):
        shutil.rmtree(self._p(rel), ignore_errors=True)

    def share_file(self, src, dst):
        target = self._p(dst)
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(self._p(src), target)
        except OSError:  # another filesystem or no hard links (e.g. some network mounts): copy
            shutil.copyfile(self._p(src), target)

    def unshare(self, rel):
        # Zarr's LocalStore already writes chunks to a temp file and renames it over the old one,
        # which breaks the link; unlinking first keeps that true whatever writes the chunk.
        self._p(rel).unlink(missing_ok=True)

    def zarr_store(self, rel, read_only):
        return zarr.storage.LocalStore(self._p(rel), read_only=read_only)

    @property
    def supports_links(self):
        return True


class FsspecRoot(Root):
    def __init__(self, url: str, storage_options: dict | None = None):
        import fsspec  # noqa: PLC0415 (only URL stores need it; zarr depends on it anyway)

        self.url = url.rstrip("/")
        self.storage_options = dict(storage_options or {})
        self.fs, self.root = fsspec.core.url_to_fs(self.url, **self.storage_options)
        self.root = self.root.rstrip("/")

    def _p(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def read_bytes(self, rel):
        try:
            return self.fs.cat_file(self._p(rel))
        except FileNotFoundError:
            return None

    def write_atomic(self, rel, data):
        self.fs.pipe_file(self._p(rel), data)  # one PUT: visible whole or not at all

    def create_exclusive(self, rel, data):
        try:
            with self.fs.open(self._p(rel), "xb") as f:
                f.write(data)
            return True
        except FileExistsError:
            return False
        except (NotImplementedError, ValueError):
            # No conditional create on this filesystem: check-then-write (a race with a
            # concurrent publisher is possible there; docs/codebook-format.md says so).
            if self.exists(rel):
                return False
            self.fs.pipe_file(self._p(rel), data)
            return True

    def _fresh(self, path: str) -> str:
        # fsspec caches listings (s3fs/gcsfs: forever) and answers `exists`/`info` from them, so
        # a long-lived reader would never see a version or chunk marker another process wrote.
        self.fs.invalidate_cache(path)
        return path

    def list(self, rel):
        try:
            entries = self.fs.ls(self._fresh(self._p(rel)), detail=False)
        except (FileNotFoundError, NotADirectoryError):
            return []
        names = {str(e).rstrip("/").rsplit("/", 1)[-1] for e in entries}
        return sorted(n for n in names if n and not n.startswith("."))

    def exists(self, rel):
        return self.fs.exists(self._fresh(self._p(rel)))

    def file_sizes(self, rel):
        top = self._p(rel).rstrip("/")
        try:
            found = self.fs.find(self._fresh(top), detail=True)
        except FileNotFoundError:
            return {}
        out = {}
        for path, info in found.items():
            path = str(path).rstrip("/")
            if info.get("type", "file") == "file" and path.startswith(top + "/"):
                out[path[len(top) + 1:]] = int(info.get("size") or 0)
        return out

    def remove_file(self, rel):
        try:
            self.fs.rm_file(self._p(rel))
        except FileNotFoundError:
            pass

    def remove_tree(self, rel):
        try:
            self.fs.rm(self._p(rel), recursive=True)
        except FileNotFoundError:
            pass

    def share_file(self, src, dst):
        self.fs.copy(self._p(src), self._p(dst))  # server-side copy on object stores

    def unshare(self, rel):
        pass  # copies are independent objects already

    def zarr_store(self, rel, read_only):
        return zarr.storage.FsspecStore.from_url(f"{self.url}/{rel}", read_only=read_only,
                                                 storage_options=self.storage_options or None)

    @property
    def supports_links(self):
        return False


def open_root(url_or_path: str | Path, storage_options: dict | None = None) -> Root:
    """A local folder for plain paths and `file://` URLs (hard links, os.replace), an fsspec root
    for other `scheme://` URLs (`memory://`, `s3://`, ...)."""
    s = str(url_or_path)
    if s.startswith("file://"):
        return LocalRoot(s[len("file://"):])
    if "://" in s:
        return FsspecRoot(s, storage_options)
    return LocalRoot(s)
