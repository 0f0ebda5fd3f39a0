"""The reference codebook file: one `.npz`, written atomically, read without pickle.

Arrays: point_ids, xyz, descriptors, sums, counts, db_image_names, db_global, `meta` (a one-
element str array holding JSON), `truncation/<key>` and `global_state/<key>` for the state
dictionaries. (The chunked, versioned Zarr store is the scalable format; this one is the simple
reference.) Also here: a small npz format for database global descriptors, the input of
`pipeline.codebook.build_codebook`.
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.codebook import CODEBOOK_FORMAT, CODEBOOK_VERSION, Codebook
from ..core.errors import FormatError, FuseLocError
from ..core.shapes import check_finite, check_shape
from .atomic import atomic_open

_ARRAYS = ("point_ids", "xyz", "descriptors", "sums", "counts", "db_image_names", "db_global")
_TRUNC, _GSTATE = "truncation/", "global_state/"


def _write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    """np.savez into a temp file beside `path`, fsync, then os.replace: readers see the old
    file or the complete new one, never a partial write."""
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)
    return Path(path)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise FormatError(path, None, f"not a readable .npz file ({e})") from e


def _json_array(obj) -> np.ndarray:
    return np.array([json.dumps(obj, sort_keys=True)])


def _parse_json_array(path: Path, arr: np.ndarray, what: str) -> dict:
    try:
        value = json.loads(str(arr.reshape(-1)[0]))
    except (IndexError, json.JSONDecodeError) as e:
        raise FormatError(path, None, f"{what} is not a JSON string array ({e})") from e
    if not isinstance(value, dict):
        raise FormatError(path, None, f"{what} must be a JSON object")
    return value


def _prefixed(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}


# ----------------------------------------------------------------------------- codebook


def save_codebook(codebook: Codebook, path: str | Path) -> Path:
    """Write `codebook` to `path` (a single .npz, atomically). Returns the path."""
    codebook.validate()
    arrays = {name: getattr(codebook, name) for name in _ARRAYS}
    arrays["meta"] = _json_array(codebook.meta)
    arrays.update({_TRUNC + k: np.asarray(v) for k, v in codebook.truncation_state.items()})
    arrays.update({_GSTATE + k: np.asarray(v) for k, v in codebook.global_state.items()})
    return _write_npz_atomic(Path(path), arrays)


def load_codebook(path: str | Path) -> Codebook:
    """Read a codebook written by `save_codebook` (bit-exact). FormatError names the file."""
    path = Path(path)
    arrays = _read_npz(path)
    missing = [k for k in (*_ARRAYS, "meta") if k not in arrays]
    if missing:
        raise FormatError(path, None, f"not a FuseLoc codebook: missing arrays {', '.join(missing)}")
    meta = _parse_json_array(path, arrays["meta"], "meta")
    if meta.get("format") != CODEBOOK_FORMAT:
        raise FormatError(path, None, f"meta format is {meta.get('format')!r}, expected {CODEBOOK_FORMAT!r}")
    if meta.get("version") != CODEBOOK_VERSION:
        raise FormatError(path, None, f"codebook version {meta.get('version')} is not supported "
                                      f"(this FuseLoc reads version {CODEBOOK_VERSION})")
    try:
        return Codebook(
            **{k: arrays[k] for k in _ARRAYS},
            truncation_state=_prefixed(arrays, _TRUNC),
            global_state=_prefixed(arrays, _GSTATE),
            meta=meta,
        )
    except FuseLocError as e:
        raise FormatError(path, None, f"inconsistent codebook: {e}") from e


# ----------------------------------------------------------------------------- global descriptors


@dataclass
class GlobalDescriptors:
    """Database global descriptors. names `[M]`, descriptors `[M x G]` float32; meta: the
    descriptor's name/tag/config (JSON-able); state: its fitted model as plain arrays."""

    names: list[str]
    descriptors: np.ndarray
    meta: dict = field(default_factory=dict)
    state: dict[str, np.ndarray] = field(default_factory=dict)

    def as_dict(self) -> dict[str, np.ndarray]:
        return dict(zip(self.names, self.descriptors))


def write_global_descriptors(path: str | Path, names, descriptors: np.ndarray, meta: dict | None = None,
                             state: dict[str, np.ndarray] | None = None) -> Path:
    """Write names `[M]` and descriptors `[M x G]` (plus meta and fitted state) to one .npz."""
    names = [str(n) for n in names]
    descriptors = np.asarray(descriptors, dtype=np.float32)
    check_shape("global descriptors", descriptors, (len(names), None))
    if len(set(names)) != len(names):
        raise FuseLocError("global descriptors: duplicate image names")
    arrays = {"names": np.array(names, dtype=str), "descriptors": descriptors, "meta": _json_array(meta or {})}
    arrays.update({_GSTATE + k: np.asarray(v) for k, v in (state or {}).items()})
    return _write_npz_atomic(Path(path), arrays)


def read_global_descriptors(path: str | Path) -> GlobalDescriptors:
    """Read global descriptors: the format `write_global_descriptors` writes, or a plain npz of
    image name -> `[G]` vector (every key an image name)."""
    path = Path(path)
    arrays = _read_npz(path)
    if "names" in arrays and "descriptors" in arrays:
        names = [str(n) for n in arrays["names"].reshape(-1)]
        desc = arrays["descriptors"]
        meta = _parse_json_array(path, arrays["meta"], "meta") if "meta" in arrays else {}
        state = _prefixed(arrays, _GSTATE)
    else:
        names = sorted(arrays)
        vectors = [arrays[n] for n in names]
        if any(v.ndim != 1 or len(v) != len(vectors[0]) for v in vectors):
            raise FormatError(path, None, "every array must be one [G] global descriptor of the same G")
        desc = np.stack(vectors) if vectors else np.zeros((0, 0), np.float32)
        meta, state = {}, {}
    if desc.ndim != 2 or len(desc) != len(names):
        raise FormatError(path, None, f"descriptors {list(desc.shape)} do not match {len(names)} names")
    if desc.dtype.kind != "f":
        raise FormatError(path, None, f"descriptors must be floating point, got {desc.dtype}")
    try:
        check_finite("global descriptors", desc)
    except FuseLocError:
        bad = names[int(np.flatnonzero(~np.isfinite(desc).all(axis=1))[0])]
        raise FormatError(path, None, f"global descriptor of {bad} contains NaN or infinite values") from None
    return GlobalDescriptors(names, desc.astype(np.float32), meta, state)
