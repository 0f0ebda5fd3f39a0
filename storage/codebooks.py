"""Open any codebook a consumer is given: a reference `.npz` file, a versioned store folder or an
object-store URL (`s3://bucket/city`, `memory://...`), optionally at a version.

    >>> version, codebook = open_codebook("stores/city")             # the latest version  # doctest: +SKIP
    >>> version, codebook = open_codebook("outputs/codebook-....npz")                       # doctest: +SKIP

A `.npz` offers one "version", its file name. Every command that consumes a codebook
(`fuseloc localize`, `run`, `batch localize`, `serve`) goes through `open_codebook`.
"""
from __future__ import annotations

from pathlib import Path

from ..core.codebook import Codebook
from ..core.errors import FormatError


def is_url(path: str | Path) -> bool:
    return "://" in str(path)


def is_store(path: str | Path) -> bool:
    """A versioned codebook store (a folder or an object-store URL), as opposed to one .npz."""
    return is_url(path) or Path(path).is_dir()


def map_name(path: str | Path) -> str:
    p = Path(path)
    return p.stem if p.suffix == ".npz" else p.name


def published_versions(path: str | Path) -> list[str]:
    """Versions the map offers, oldest first (a .npz codebook: its file name)."""
    if is_store(path):
        from .codebook_store import CodebookStore

        return CodebookStore(path).versions()
    p = Path(path)
    if not p.is_file():
        raise FormatError(p, None, "map: no such codebook store folder or .npz file")
    return [p.name]


def latest_version(path: str | Path) -> str | None:
    if is_store(path):
        from .codebook_store import CodebookStore

        return CodebookStore(path).latest()
    return Path(path).name


def open_codebook(path: str | Path, version: str | None = None) -> tuple[str, Codebook]:
    """(version id, Codebook) of `version` (None: the latest). Unknown versions raise the
    store's VersionNotFound (a FuseLocError and KeyError)."""
    if is_store(path):
        from .codebook_store import CodebookStore

        reader = CodebookStore(path).open(version)
        return reader.version, reader.to_codebook()
    from .codebook_file import load_codebook
    from .codebook_store import VersionNotFound

    p = Path(path)
    if version is not None and version != p.name:
        raise VersionNotFound(f"no codebook version {version!r} in {p}; published: {p.name}")
    return p.name, load_codebook(p)
