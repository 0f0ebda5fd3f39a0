"""Statistics rows of the map stage, and errors carried back in them.

Ray Data wraps an exception raised in a `map_batches` function in a `UserCodeException` that
no longer holds the original, so the caller (and the CLI) would only see a Ray traceback. The
shard functions therefore catch FuseLocError and return it in the row's `error` column; the
driver re-raises it (`raise_row_error`), as its own class where it survives pickling.
"""
from __future__ import annotations

import base64
import pickle
from collections.abc import Callable, Iterable

import numpy as np

from ...core.errors import FuseLocError


class ShardFailedError(FuseLocError):
    """A shard failed with an error that could not travel back as itself."""


def shard_rows(shards: Iterable, encode: Callable[[int], dict]) -> dict[str, np.ndarray]:
    """`encode(shard) -> row dict` for each shard id, as a batch; a FuseLocError becomes a row
    with `error` set (the remaining shards of the batch are not run)."""
    rows = []
    for shard in map(int, shards):
        try:
            rows.append({**encode(shard), "error": ""})
        except FuseLocError as e:
            rows = [{"shard": shard, "observations": 0, "skipped": False, "error": _dump(e, shard)}]
            break
    keys = rows[0].keys()
    return {key: np.array([r[key] for r in rows]) for key in keys}


def _dump(error: FuseLocError, shard: int) -> str:
    """The pickled error as base64 text (a numpy bytes column would strip trailing NUL bytes)."""
    try:
        data = pickle.dumps(error)
        pickle.loads(data)  # e.g. FormatError's constructor does not take its message back
    except Exception:
        data = pickle.dumps(ShardFailedError(f"shard {shard}: {type(error).__name__}: {error}"))
    return base64.b64encode(data).decode("ascii")


def raise_row_error(row: dict) -> None:
    """Re-raise the error a row carries (no-op for a row without one)."""
    data = row.get("error")
    if data:
        raise pickle.loads(base64.b64decode(data))
