"""Pose lists in the visuallocalization.net benchmark format: `name qw qx qy qz tx ty tz`.

Each line is one image's cam_from_world: the world-to-camera rotation as a unit quaternion in
w, x, y, z order, then the translation (x_cam = R x_world + t). Ground-truth lists use the same
format. pycolmap stores quaternions internally as x, y, z, w; this module is where the order is
converted, so nothing else has to care. An unlocalized query simply has no line.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import FormatError
from ..core.geometry import quat_wxyz, rotation_from_wxyz
from .atomic import write_text_atomic
from .text import format_float, parse_floats, read_lines

logger = logging.getLogger(__name__)

# Files written with 6 significant digits have quaternion norms off by up to ~1e-6; anything
# much larger means the numbers are not a rotation (swapped columns, degrees, a typo).
DEFAULT_QUATERNION_TOLERANCE = 1e-3


def read_poses(path: str | Path, quaternion_tolerance: float = DEFAULT_QUATERNION_TOLERANCE) -> dict[str, pycolmap.Rigid3d]:
    """Read a pose list into {name: cam_from_world}. Quaternions within `quaternion_tolerance`
    of unit norm are normalized. Raises FormatError (file and line) on a missing file, a line
    without exactly 8 fields, a non-numeric/NaN/inf value, a non-unit quaternion or a name
    listed twice."""
    path = Path(path)
    poses: dict[str, pycolmap.Rigid3d] = {}
    first_line: dict[str, int] = {}
    for line, fields in read_lines(path, "pose list"):
        if len(fields) != 8:
            raise FormatError(path, line, f"expected 'name qw qx qy qz tx ty tz' (8 fields), got {len(fields)}")
        name = fields[0]
        qw, qx, qy, qz, tx, ty, tz = parse_floats(path, line, fields[1:], "qw qx qy qz tx ty tz")
        norm = float(np.linalg.norm([qw, qx, qy, qz]))
        if abs(norm - 1.0) > quaternion_tolerance:
            raise FormatError(path, line, f"quaternion (qw qx qy qz) has norm {norm:.6g}, not 1 (tolerance {quaternion_tolerance:g})")
        if name in first_line:
            raise FormatError(path, line, f"image {name!r} already has a pose on line {first_line[name]}")
        first_line[name] = line
        poses[name] = pycolmap.Rigid3d(rotation_from_wxyz([qw, qx, qy, qz]), np.array([tx, ty, tz]))
    logger.debug("read %d poses from %s", len(poses), path)
    return poses


def write_poses(poses: Mapping[str, pycolmap.Rigid3d | None], path: str | Path) -> Path:
    """Write {name: cam_from_world} as a pose list, sorted by name, at full float precision.
    None entries (unlocalized queries) get no line. Returns the path."""
    path = Path(path)
    lines = []
    for name in sorted(poses):
        pose = poses[name]
        if pose is None:
            continue
        if not name or any(c.isspace() for c in name):
            raise FormatError(path, None, f"cannot write image name {name!r}: empty or contains whitespace")
        values = [*quat_wxyz(pose.rotation), *pose.translation]
        if not np.all(np.isfinite(values)):
            raise FormatError(path, None, f"cannot write a non-finite pose for {name!r}")
        lines.append(name + " " + " ".join(format_float(v) for v in values) + "\n")
    return write_text_atomic(path, "".join(lines))
