"""hloc image-pair files: one pair per line, `name0 name1`, names relative to the images root.

Blank lines and lines starting with `#` are ignored. Names cannot contain whitespace (the
format has no quoting), so the writer refuses them rather than write an unreadable file.

Pair-match files (`write_pair_matches` / `read_pair_matches`): the matches and verified matches
of a list of pairs, one `.npz` written atomically (a shard of the map geometry job: presence
means complete). Arrays: `names0`, `names1` `[P]` str; `match_offsets`, `inlier_offsets`
`[P + 1]` int64; `matches` `[M x 2]`, `inliers` `[K x 2]` int32 keypoint indices (pair p's rows
are `offsets[p]:offsets[p + 1]`); `key` (a unicode scalar: what the file was computed for, so a
reader can refuse a stale one). Read with `allow_pickle=False`.
"""
from __future__ import annotations

import zipfile
from collections.abc import Collection, Iterable, Sequence
from pathlib import Path

import numpy as np

from ..core.errors import FormatError, FuseLocError
from .atomic import atomic_open, write_text_atomic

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


PairMatchRows = tuple[str, str, np.ndarray, np.ndarray]  # name0, name1, matches [M x 2], inliers [K x 2]
_MATCH_KEYS = ("names0", "names1", "match_offsets", "inlier_offsets", "matches", "inliers", "key")


def _stack(parts: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    rows = [np.asarray(p, dtype=np.int64).reshape(-1, 2) for p in parts]
    offsets = np.cumsum([0] + [len(r) for r in rows]).astype(np.int64)
    if rows and offsets[-1] and max(int(r.max(initial=0)) for r in rows) >= 2**31:
        raise FuseLocError("keypoint index beyond int32 in a pair-match file")
    return offsets, (np.concatenate(rows) if rows else np.zeros((0, 2))).astype(np.int32)


def write_pair_matches(path: str | Path, rows: Iterable[PairMatchRows], key: str = "") -> Path:
    """Write (name0, name1, matches `[M x 2]`, inliers `[K x 2]`) rows atomically. Returns the path."""
    rows = list(rows)
    match_offsets, matches = _stack([r[2] for r in rows])
    inlier_offsets, inliers = _stack([r[3] for r in rows])
    arrays = {"names0": np.array([r[0] for r in rows], dtype=str), "names1": np.array([r[1] for r in rows], dtype=str),
              "match_offsets": match_offsets, "inlier_offsets": inlier_offsets, "matches": matches,
              "inliers": inliers, "key": np.asarray(str(key))}
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)
    return Path(path)


def read_pair_matches(path: str | Path) -> tuple[list[PairMatchRows], str]:
    """(rows, key) of a pair-match file; rows as written, matches and inliers int64. Raises
    FormatError naming the file when it is unreadable or inconsistent."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in _MATCH_KEYS if k not in data.files]
            if missing:
                raise FormatError(path, None, f"not a pair-match file: missing arrays {missing}")
            a = {k: data[k] for k in _MATCH_KEYS}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        if isinstance(e, FuseLocError):
            raise
        raise FormatError(path, None, f"unreadable pair-match file ({type(e).__name__}: {e})") from None
    n = len(a["names0"])
    for offsets, values in (("match_offsets", "matches"), ("inlier_offsets", "inliers")):
        offsets, values = a[offsets], a[values]
        if (len(a["names1"]) != n or offsets.shape != (n + 1,) or values.ndim != 2 or values.shape[1] != 2
                or offsets[0] != 0 or offsets[-1] != len(values) or (np.diff(offsets) < 0).any()):
            raise FormatError(path, None, "inconsistent pair-match file (rows and offsets disagree)")
    mo, io = a["match_offsets"], a["inlier_offsets"]
    rows = [(str(a["names0"][p]), str(a["names1"][p]), a["matches"][mo[p]:mo[p + 1]].astype(np.int64),
             a["inliers"][io[p]:io[p + 1]].astype(np.int64)) for p in range(n)]
    return rows, str(a["key"])
