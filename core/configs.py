"""Typed configuration to and from JSON: one pair of functions for every config dataclass.

Configs are frozen dataclasses that may nest (a LocalizerConfig holds an IndexConfig, a
PoseConfig...). `config_to_dict` gives plain JSON-able dicts; `config_from_dict` reads them back,
recursing into nested dataclass fields by their type hints, turning JSON lists into tuples and
refusing unknown keys, so a config survives codebook meta, run records and Serve files intact.

    >>> d = config_to_dict(config)                                  # doctest: +SKIP
    >>> config_from_dict(type(config), json.loads(json.dumps(d))) == config   # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses
import types
import typing
from functools import lru_cache

from .errors import FuseLocError


def config_to_dict(config) -> dict:
    """A config dataclass -> plain JSON data: nested configs become nested dicts and tuples
    lists, exactly what a reader of the JSON (or YAML) file gets back."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise FuseLocError(f"not a config dataclass: {type(config).__name__}")
    return _plain(dataclasses.asdict(config))


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def config_from_dict(cls, d: dict):
    """The inverse of `config_to_dict` for `cls`, from a dict read back from JSON."""
    if not isinstance(d, dict):
        raise FuseLocError(f"{cls.__name__}: expected a mapping, got {type(d).__name__}")
    hints = _field_types(cls)
    unknown = sorted(set(d) - set(hints))
    if unknown:
        raise FuseLocError(f"{cls.__name__}: unknown field(s) {unknown}")
    try:
        return cls(**{k: _value(hints[k], v) for k, v in d.items()})
    except TypeError as e:  # a required field missing, a wrong type deep inside
        raise FuseLocError(f"{cls.__name__}: {e}") from None


@lru_cache(maxsize=None)
def _field_types(cls) -> dict:
    if not dataclasses.is_dataclass(cls):
        raise FuseLocError(f"not a config dataclass: {cls!r}")
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, typing.Any) for f in dataclasses.fields(cls) if f.init}


def _value(tp, v):
    """A JSON value for a field of type `tp`: nested dataclasses recurse, lists become tuples."""
    if v is None:
        return None
    nested = _dataclass_in(tp)
    if nested is not None and isinstance(v, dict):
        return config_from_dict(nested, v)
    return _tuples(v)


def _dataclass_in(tp):
    """The dataclass in `tp`, `tp | None` or `Optional[tp]` (None when there is none)."""
    if dataclasses.is_dataclass(tp):
        return tp
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        found = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)]
        return found[0] if len(found) == 1 else None
    return None


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, list) else x
