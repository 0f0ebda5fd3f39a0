"""Reading typed configuration back from JSON (codebook meta, run records, Serve configs)."""
from __future__ import annotations

from dataclasses import fields

from .errors import FuseLocError


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x


def config_from_dict(cls, d: dict):
    """A frozen config dataclass from `asdict` output read back from JSON (lists -> tuples)."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise FuseLocError(f"{cls.__name__}: unknown field(s) {unknown}")
    return cls(**{k: _tuples(v) for k, v in d.items()})
