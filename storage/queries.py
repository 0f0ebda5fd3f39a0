"""hloc query lists: one query per line, `name MODEL WIDTH HEIGHT params...`.

MODEL is a COLMAP camera model name (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, OPENCV, ...) and
params are exactly that model's parameters in COLMAP order and pixel convention (the centre of
the top-left pixel is (0.5, 0.5)). Blank lines and `#` comments are ignored. Example:

    night/IMG_0001.jpg SIMPLE_RADIAL 1600 1200 1469.2 800 600 -0.0353
"""
from __future__ import annotations

import functools
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import pycolmap

from ..core.errors import FormatError
from .atomic import write_text_atomic
from .text import format_float, parse_floats, parse_positive_int, read_lines

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class QueryEntry:
    """One query image: its name (relative to the query images root) and calibrated camera."""

    name: str
    camera: pycolmap.Camera


@functools.cache
def camera_model_param_counts() -> Mapping[str, int]:
    """{COLMAP camera model name: number of params}, taken from pycolmap itself so the table
    can never disagree with the library that consumes the cameras."""
    counts = {}
    for name, model_id in pycolmap.CameraModelId.__members__.items():
        if model_id.value < 0:  # INVALID
            continue
        counts[name] = len(pycolmap.Camera.create_from_model_name(0, name, 1.0, 1, 1).params)
    return MappingProxyType(counts)


def parse_camera_fields(path: Path, line: int, fields: list[str], label: str = "name") -> tuple[str, pycolmap.Camera]:
    """One `LABEL MODEL WIDTH HEIGHT params...` line (hloc query lists, CMU intrinsics) ->
    (its first field, the pycolmap.Camera). Raises FormatError (file and line) on a short
    line, an unknown model, a wrong number of params, a bad number or a non-positive size."""
    counts = camera_model_param_counts()
    if len(fields) < 4:
        raise FormatError(path, line, f"expected '{label} MODEL WIDTH HEIGHT params...', got {len(fields)} field(s)")
    model = fields[1]
    if model not in counts:
        raise FormatError(path, line, f"unknown camera model {model!r}; known: {', '.join(sorted(counts))}")
    width = parse_positive_int(path, line, fields[2], "WIDTH")
    height = parse_positive_int(path, line, fields[3], "HEIGHT")
    params = fields[4:]
    if len(params) != counts[model]:
        raise FormatError(path, line, f"camera model {model} takes {counts[model]} params, got {len(params)}")
    values = parse_floats(path, line, params, f"{model} params")
    return fields[0], pycolmap.Camera(model=model, width=width, height=height, params=values)


def read_query_list(path: str | Path) -> list[QueryEntry]:
    """Read an hloc query list. Raises FormatError (file and line) on a missing file, a short
    line, an unknown camera model, a wrong number of params, a non-numeric or non-finite value,
    a non-positive width/height, or a name that appears twice."""
    path = Path(path)
    entries: list[QueryEntry] = []
    first_line: dict[str, int] = {}
    for line, fields in read_lines(path, "query list"):
        name, camera = parse_camera_fields(path, line, fields)
        if name in first_line:
            raise FormatError(path, line, f"query {name!r} already listed on line {first_line[name]}")
        first_line[name] = line
        entries.append(QueryEntry(name, camera))
    logger.debug("read %d queries from %s", len(entries), path)
    return entries


def write_query_list(entries: Iterable[QueryEntry], path: str | Path) -> Path:
    """Write an hloc query list (full float precision, in the given order). Returns the path."""
    path = Path(path)
    lines = []
    seen = set()
    for entry in entries:
        if not entry.name or any(c.isspace() for c in entry.name):
            raise FormatError(path, None, f"cannot write query name {entry.name!r}: empty or contains whitespace")
        if entry.name in seen:
            raise FormatError(path, None, f"cannot write query {entry.name!r} twice")
        seen.add(entry.name)
        cam = entry.camera
        params = " ".join(format_float(p) for p in cam.params)
        lines.append(f"{entry.name} {cam.model.name} {cam.width} {cam.height} {params}\n")
    return write_text_atomic(path, "".join(lines))
