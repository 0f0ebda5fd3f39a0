"""Per-query localization records as a Parquet table (one row per query).

Columns: name, localized, qvec (qw qx qy qz, world-to-camera, COLMAP order; null when not
localized), tvec (tx ty tz, or null), num_matches, num_inliers, one `time_<stage>` column of
seconds per timed stage (null where a query did not time that stage), variant, reason,
score (the verification score, `pipeline.verification`; null where no pose was scored; tables
written before it existed read back with None), and info_json (the free-form `info` dict as
JSON; NumPy values come back as lists/numbers).
Files are written atomically: readers never see a half-written table.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pycolmap

from ..core.errors import FormatError
from ..core.geometry import quat_wxyz, rotation_from_wxyz
from ..core.results import LocalizationResult
from .atomic import atomic_output  # noqa: F401 (re-exported: the helper used to live here)

TIME_PREFIX = "time_"
FORMAT_KEY = b"fuseloc.records"
FORMAT_VERSION = b"1"
REQUIRED_COLUMNS = ("name", "localized", "qvec", "tvec", "num_matches", "num_inliers", "variant", "reason")


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"info value of type {type(x).__name__} is not JSON-serializable")


def _qvec(cam_from_world: pycolmap.Rigid3d) -> list[float]:
    return [float(v) for v in quat_wxyz(cam_from_world.rotation)]


def records_table(results: list[LocalizationResult]) -> pa.Table:
    """The Arrow table `write_records` stores."""
    stages = sorted({s for r in results for s in r.timings})
    poses = [r.cam_from_world for r in results]
    columns = {
        "name": pa.array([r.name for r in results], pa.string()),
        "localized": pa.array([p is not None for p in poses], pa.bool_()),
        "qvec": pa.array([None if p is None else _qvec(p) for p in poses], pa.list_(pa.float64(), 4)),
        "tvec": pa.array([None if p is None else [float(v) for v in p.translation] for p in poses],
                         pa.list_(pa.float64(), 3)),
        "num_matches": pa.array([int(r.num_matches) for r in results], pa.int64()),
        "num_inliers": pa.array([int(r.num_inliers) for r in results], pa.int64()),
    }
    for s in stages:
        columns[TIME_PREFIX + s] = pa.array([r.timings.get(s) for r in results], pa.float64())
    columns["variant"] = pa.array([r.variant for r in results], pa.string())
    columns["reason"] = pa.array([r.reason for r in results], pa.string())
    columns["score"] = pa.array([None if r.score is None else float(r.score) for r in results], pa.float64())
    columns["info_json"] = pa.array([json.dumps(r.info, default=_json_default, sort_keys=True) for r in results],
                                    pa.string())
    table = pa.table(columns)
    return table.replace_schema_metadata({FORMAT_KEY: FORMAT_VERSION})


def write_records(results: list[LocalizationResult], path: str | Path) -> Path:
    """Write `results` to a Parquet file at `path` (atomically: temp file, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = records_table(results)
    with atomic_output(path) as tmp:
        pq.write_table(table, tmp)
    return path


def read_records(path: str | Path) -> list[LocalizationResult]:
    """Read a table written by `write_records`. Errors name the file (and the row, 1-based)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "records file not found")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise FormatError(path, None, f"not a Parquet records table: {e}") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise FormatError(path, None, f"missing column(s): {', '.join(missing)}")
    stages = [c[len(TIME_PREFIX):] for c in table.column_names if c.startswith(TIME_PREFIX)]
    rows = table.to_pylist()
    out = []
    for i, row in enumerate(rows, start=1):
        q, t = row["qvec"], row["tvec"]
        if row["localized"] != (q is not None and t is not None):
            raise FormatError(path, i, f"{row['name']!r}: 'localized' disagrees with qvec/tvec")
        pose = None
        if q is not None:
            if not np.isfinite(q).all() or not np.isfinite(t).all() or abs(np.linalg.norm(q) - 1) > 1e-3:
                raise FormatError(path, i, f"{row['name']!r}: qvec must be a finite unit quaternion, tvec finite")
            pose = pycolmap.Rigid3d(rotation_from_wxyz(q), np.array(t, dtype=np.float64))
        timings = {s: row[TIME_PREFIX + s] for s in stages if row[TIME_PREFIX + s] is not None}
        try:
            info = json.loads(row["info_json"]) if row.get("info_json") else {}
        except json.JSONDecodeError as e:
            raise FormatError(path, i, f"info_json is not JSON: {e}") from None
        out.append(LocalizationResult(
            name=row["name"], cam_from_world=pose, num_matches=int(row["num_matches"]),
            num_inliers=int(row["num_inliers"]), timings=timings, variant=row["variant"] or "",
            reason=row["reason"] or "", info=info, score=row.get("score"),
        ))
    return out
