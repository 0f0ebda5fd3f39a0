"""Result files as each benchmark expects them (Cambridge's local evaluation is
`pipeline.cambridge_table`).

visuallocalization.net takes one text file per dataset, one line per localized query:
`name qw qx qy qz tx ty tz` (cam_from_world, storage.poses' format). What differs is the name:

    aachen    basename            IMG_20161227_173116.jpg
    cmu       basename            img_01305_c1_1287503834101228us.jpg  (all slices in one file)
    robotcar  camera/name         rear/1417176458999821.jpg
    cambridge as in the query list (evaluated locally: median errors per scene, 'cm / deg')

Unlocalized queries get no line (the benchmark counts them as failures). Two queries whose
submission names collide are an error, never a silent overwrite.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import pycolmap

from ..core.errors import FormatError, FuseLocError, UnknownNameError
from .poses import read_poses, write_poses

logger = logging.getLogger(__name__)

BENCHMARKS = ("aachen", "robotcar", "cmu", "cambridge")
# File name prefixes (benchmark names as visuallocalization.net spells them).
FILE_PREFIX = {"aachen": "Aachen-v1.1", "robotcar": "RobotCar-Seasons-v2", "cmu": "Extended-CMU-Seasons",
               "cambridge": "Cambridge-Landmarks"}


def _check_benchmark(benchmark: str) -> None:
    if benchmark not in BENCHMARKS:
        raise UnknownNameError("benchmark", benchmark, BENCHMARKS)


def submission_name(benchmark: str, name: str) -> str:
    """The name a benchmark expects for query `name` (relative to the images root)."""
    _check_benchmark(benchmark)
    parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
    if not parts:
        raise FuseLocError(f"empty query name {name!r}")
    if benchmark in ("aachen", "cmu"):
        return parts[-1]
    if benchmark == "robotcar":
        if len(parts) < 2:
            raise FuseLocError(f"RobotCar query {name!r} has no camera folder (expected '[condition/]camera/name')")
        return "/".join(parts[-2:])
    return "/".join(parts)


def submission_path(benchmark: str, out_dir: str | Path, method: str) -> Path:
    """`out_dir/<Benchmark>_<method>.txt`, e.g. `Aachen-v1.1_fuseloc-light.txt`."""
    _check_benchmark(benchmark)
    if not method or any(c.isspace() or c in "/\\" for c in method):
        raise FuseLocError(f"method label {method!r} must be non-empty, without whitespace or slashes")
    return Path(out_dir) / f"{FILE_PREFIX[benchmark]}_{method}.txt"


def to_submission(benchmark: str, estimates: Mapping[str, pycolmap.Rigid3d | None], source: str | Path = "<estimates>"
                  ) -> dict[str, pycolmap.Rigid3d | None]:
    """{submission name: pose}: names converted; FormatError when two queries collide."""
    out: dict[str, pycolmap.Rigid3d | None] = {}
    origin: dict[str, str] = {}
    for name, pose in estimates.items():
        key = submission_name(benchmark, name)
        if key in origin:
            raise FormatError(source, None, f"queries {origin[key]!r} and {name!r} both become {key!r} in the "
                              f"{benchmark} submission")
        origin[key] = name
        out[key] = pose
    return out


def write_submission(benchmark: str, estimates: Mapping[str, pycolmap.Rigid3d | None], path: str | Path) -> Path:
    """Write {query name: cam_from_world or None} as the benchmark's result file (names
    converted by `submission_name`, sorted; None gets no line). Returns the path."""
    path = Path(path)
    poses = to_submission(benchmark, estimates, path)
    written = write_poses(poses, path)
    logger.info("%s submission %s: %d of %d queries localized", benchmark, path,
                sum(p is not None for p in poses.values()), len(poses))
    return written


def merge_cmu_slices(slice_results: Sequence[str | Path], path: str | Path) -> Path:
    """Concatenate per-slice CMU result files (pose lists; names with or without folders)
    into one submission with basenames. A query in two files is an error naming both."""
    merged: dict[str, pycolmap.Rigid3d] = {}
    origin: dict[str, Path] = {}
    for result in map(Path, slice_results):
        for name, pose in to_submission("cmu", read_poses(result), result).items():
            if name in origin:
                raise FormatError(result, None, f"query {name!r} is also in {origin[name]}")
            origin[name] = result
            merged[name] = pose
    return write_poses(merged, path)
