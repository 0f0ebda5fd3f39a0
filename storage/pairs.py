"""hloc image-pair files: one pair per line, `name0 name1`, names relative to the images root.

Blank lines and lines starting with `#` are ignored. Names cannot contain whitespace (the
format has no quoting), so the writer refuses them rather than write an unreadable file.
"""
from __future__ import annotations

from collections.abc import Collection, Iterable
from pathlib import Path

from ..core.errors import FormatError, FuseLocError
from .atomic import write_text_atomic

Pair = tuple[str, str]


def read_pairs(path: str | Path, known_names: Collection[str] | None = None) -> list[Pair]:
    """Read a pair file. Returns the pairs in file order, duplicates (in either order) dropped.

    `known_names`: if given, every name must be one of them (e.g. the images of the model the
    pairs are for). Raises FormatError naming file:line on a malformed line, a self-pair or an
    unknown name; FuseLocError if the file does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise FuseLocError(f"pair file not found: {path}")
    known = set(known_names) if known_names is not None else None
    pairs: list[Pair] = []
    seen: set[frozenset[str]] = set()
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            tokens = text.split()
            if len(tokens) != 2:
                raise FormatError(path, lineno, f"expected 'name0 name1', got {len(tokens)} fields: {text!r}")
            name0, name1 = tokens
            if name0 == name1:
                raise FormatError(path, lineno, f"image paired with itself: {name0!r}")
            if known is not None:
                for name in (name0, name1):
                    if name not in known:
                        raise FormatError(path, lineno, f"unknown image {name!r} (not in the model)")
            key = frozenset((name0, name1))
            if key not in seen:
                seen.add(key)
                pairs.append((name0, name1))
    return pairs


def write_pairs(pairs: Iterable[Pair], path: str | Path) -> Path:
    """Write pairs as `name0 name1` lines. Returns the path. Raises FuseLocError on a name that
    is empty or contains whitespace."""
    path = Path(path)
    lines = []
    for name0, name1 in pairs:
        for name in (name0, name1):
            if not name or any(c.isspace() for c in name):
                raise FuseLocError(f"image name {name!r} cannot be written to a pair file (empty or whitespace)")
        lines.append(f"{name0} {name1}\n")
    return write_text_atomic(path, "".join(lines))  # readers never see a half-written file
