"""Cambridge Landmarks, evaluated locally: median errors per scene and the paper's table
(its ground truth is public, so FuseLoc scores it itself; the other benchmarks are scored by
visuallocalization.net from `storage.submission` files)."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import FuseLocError
from ..storage.poses import read_poses
from .evaluation import DEFAULT_THRESHOLDS, Evaluation, evaluate, format_pose_error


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
    from ..storage.manifest import load_manifest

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
    from ..storage.datasets.cambridge import SCENE_LABELS, SCENES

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
