"""Result files as each benchmark expects them, and Cambridge's local evaluation.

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

import numpy as np
import pycolmap

from ..core.errors import FormatError, FuseLocError, UnknownNameError
from ..pipeline.evaluation import (
    DEFAULT_THRESHOLDS,
    Evaluation,
    evaluate,
    format_pose_error,
)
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


def evaluate_cambridge(estimates: Mapping[str, Mapping[str, pycolmap.Rigid3d | None]],
                       ground_truth: Mapping[str, Mapping[str, pycolmap.Rigid3d]],
                       thresholds=DEFAULT_THRESHOLDS) -> dict[str, Evaluation]:
    """{scene: Evaluation} with pipeline.evaluation.evaluate (its one pose error); every
    ground-truth query counts, unlocalized ones as failures. Scenes must match."""
    if set(estimates) != set(ground_truth):
        raise FuseLocError(f"scenes with estimates {sorted(estimates)} differ from scenes with ground truth {sorted(ground_truth)}")
    return {scene: evaluate(estimates[scene], ground_truth[scene], thresholds) for scene in ground_truth}


def evaluate_cambridge_files(results: Mapping[str, str | Path], manifests: Mapping[str, str | Path],
                             thresholds=DEFAULT_THRESHOLDS) -> dict[str, Evaluation]:
    """As `evaluate_cambridge`, from {scene: result pose list} and {scene: prepared dataset.json}."""
    from .manifest import load_manifest  # noqa: PLC0415

    gt = {}
    for scene, m in manifests.items():
        manifest = load_manifest(m).resolve()
        if manifest.ground_truth is None:
            raise FuseLocError(f"{manifest.source}: dataset {manifest.name} has no ground truth")
        gt[scene] = read_poses(manifest.ground_truth)
    return evaluate_cambridge({s: read_poses(p) for s, p in results.items()}, gt, thresholds)


def _cell(t_m: float, r_deg: float) -> str:
    return format_pose_error(t_m, r_deg, "{t}/{r}")


def cambridge_averages(evaluations: Mapping[str, Evaluation]) -> tuple[float, float]:
    """(mean over scenes of the median translation error in m, of the median rotation error
    in degrees): the paper's 'Average' column. Medians count failures as infinite."""
    t = [e.median_translation_error_m for e in evaluations.values()]
    r = [e.median_rotation_error_deg for e in evaluations.values()]
    return float(np.mean(t)), float(np.mean(r))


def format_cambridge_table(rows: Mapping[str, Mapping[str, Evaluation]]) -> str:
    """The paper's Cambridge table: one row per method, one column per scene (Court, King's,
    Hospital, Shop, St. Mary's, in that order, for the scenes present) and the average; cells
    'cm/deg' of the median errors over all queries (failures infinite)."""
    from .datasets.cambridge import SCENE_LABELS, SCENES  # noqa: PLC0415

    if not rows:
        raise FuseLocError("nothing to format: no methods")
    present = {s for evals in rows.values() for s in evals}
    scenes = [s for s in SCENES if s in present] + sorted(present - set(SCENES))
    for method, evals in rows.items():
        if set(evals) != set(scenes):
            raise FuseLocError(f"method {method!r} lacks scene(s) {sorted(set(scenes) - set(evals))}: averages would not compare")
    heads = ["method", *(SCENE_LABELS.get(s, s) for s in scenes), "Average (cm/deg)"]
    body = [[method, *(_cell(evals[s].median_translation_error_m, evals[s].median_rotation_error_deg) for s in scenes),
             _cell(*cambridge_averages(evals))] for method, evals in rows.items()]
    widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(heads)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(heads), line(["-" * w for w in widths]), *(line(r) for r in body),
                      "median translation (cm) / rotation (deg) error over all queries; failures count as infinite"])
