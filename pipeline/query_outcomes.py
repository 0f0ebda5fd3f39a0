"""What happened to each query, in the terms the pictures draw: where it truly was, where it was
estimated (or where verification refused to put it), how far off, and which kind of outcome it
is. The top-down map (`pipeline.viz.plot_query_map`) and the 3D view (`pipeline.view_3d`) both
draw a `QueryOutcomes`.

Kinds (`QueryOutcomes.kinds`):
    right     a returned pose within PRECISION_THRESHOLD (5 m, 10 deg) of the truth
    wrong     a returned pose beyond it
    rejected  verification refused the pose (the records keep the refused pose)
    no pose   nothing to verify (too few matches or inliers), or no result at all
    estimated a returned pose with no ground truth to compare
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pycolmap

from ..core.errors import FuseLocError
from ..core.geometry import camera_center, pose_error
from ..core.results import LocalizationResult
from .evaluation import PRECISION_THRESHOLD, estimates_from_records, evaluate, scored_pose

RIGHT, WRONG, REJECTED, NO_POSE, ESTIMATED = "right", "wrong", "rejected", "no pose", "estimated"
KINDS = (RIGHT, WRONG, REJECTED, NO_POSE, ESTIMATED)


def centres(poses: Sequence[pycolmap.Rigid3d | None]) -> np.ndarray:
    """`[N x 3]` camera centres in world coordinates, NaN rows for None."""
    out = np.full((len(poses), 3), np.nan)
    for i, p in enumerate(poses):
        if p is not None:
            out[i] = camera_center(p)
    return out


@dataclass(frozen=True, eq=False)
class QueryOutcomes:
    """Per query, aligned to `names` (sorted): poses (None where there is none), errors `[N]`
    (metres, degrees; inf where no pose was returned, NaN where there is no ground truth),
    verification scores `[N]` (NaN where none), the records' failure reasons ("" where none)
    and the kind (module docstring)."""

    names: tuple[str, ...]
    true_poses: tuple[pycolmap.Rigid3d | None, ...]
    estimated_poses: tuple[pycolmap.Rigid3d | None, ...]
    refused_poses: tuple[pycolmap.Rigid3d | None, ...]
    translation_errors_m: np.ndarray
    rotation_errors_deg: np.ndarray
    scores: np.ndarray
    reasons: tuple[str, ...]
    kinds: tuple[str, ...]

    @property
    def num_queries(self) -> int:
        return len(self.names)

    @property
    def has_ground_truth(self) -> bool:
        return all(p is not None for p in self.true_poses)

    def count(self, *kinds: str) -> int:
        return sum(k in kinds for k in self.kinds)

    def mask(self, *kinds: str) -> np.ndarray:
        """`[N]` bool: the queries of these kinds."""
        return np.array([k in kinds for k in self.kinds], dtype=bool)

    @property
    def true_centres(self) -> np.ndarray:
        """`[N x 3]` (NaN rows without ground truth)."""
        return centres(self.true_poses)

    @property
    def estimated_centres(self) -> np.ndarray:
        """`[N x 3]` (NaN rows where no pose was returned)."""
        return centres(self.estimated_poses)

    @property
    def refused_centres(self) -> np.ndarray:
        """`[N x 3]` (NaN rows where verification refused nothing)."""
        return centres(self.refused_poses)


def _kind(estimate, refused, truth, t_err: float, r_err: float) -> str:
    if estimate is None:
        return REJECTED if refused is not None else NO_POSE
    if truth is None:
        return ESTIMATED
    return RIGHT if t_err <= PRECISION_THRESHOLD[0] and r_err <= PRECISION_THRESHOLD[1] else WRONG


def query_outcomes(ground_truth: Mapping[str, pycolmap.Rigid3d] | None = None,
                   estimates: Mapping[str, pycolmap.Rigid3d | None] | None = None,
                   records: Sequence[LocalizationResult] | None = None) -> QueryOutcomes:
    """The outcome of every query. `estimates`: cam_from_world per query name (default: the
    records' poses); `records`: localization records, for refused poses, scores and reasons.

    With `ground_truth`, its queries are the ones drawn, errors come from `evaluate` (the one
    error definition), and estimates or records naming queries it does not hold are an error.
    Without, the queries are those of `estimates` and `records`, with NaN errors."""
    if estimates is None:
        estimates = estimates_from_records(records) if records is not None else {}
    if ground_truth is None and not estimates and not records:
        raise FuseLocError("query outcomes: no ground truth, estimates or records")
    by_name = {r.name: r for r in records or ()}
    if records is not None and len(by_name) != len(records):
        estimates_from_records(records)  # raises, naming the duplicates
    if ground_truth is not None:
        evaluation = evaluate(estimates, ground_truth, records=records)  # checks names, computes errors
        names = evaluation.names
        t_err, r_err = evaluation.translation_errors_m, evaluation.rotation_errors_deg
        truth = tuple(ground_truth[n] for n in names)
    else:
        names = tuple(sorted({*estimates, *by_name}))
        t_err = r_err = np.full(len(names), math.nan)
        truth = (None,) * len(names)
    est = tuple(estimates.get(n) for n in names)
    refused = tuple(scored_pose(by_name[n]) if n in by_name and est[i] is None else None
                    for i, n in enumerate(names))
    scores = np.array([math.nan if n not in by_name or by_name[n].score is None else float(by_name[n].score)
                       for n in names], dtype=np.float64)
    reasons = tuple(by_name[n].reason if n in by_name else ("" if e is not None else "no pose in the results")
                    for n, e in zip(names, est))
    kinds = tuple(_kind(e, f, g, t, r) for e, f, g, t, r in zip(est, refused, truth, t_err, r_err))
    return QueryOutcomes(names, truth, est, refused, np.array(t_err, dtype=np.float64),
                         np.array(r_err, dtype=np.float64), scores, reasons, kinds)


def refused_errors(outcomes: QueryOutcomes) -> np.ndarray:
    """`[N x 2]` (metres, degrees) of each refused pose against the truth (NaN where there is
    no refused pose or no ground truth): was verification right to refuse it?"""
    out = np.full((outcomes.num_queries, 2), np.nan)
    for i, (refused, truth) in enumerate(zip(outcomes.refused_poses, outcomes.true_poses)):
        if refused is not None and truth is not None:
            out[i] = pose_error(refused, truth)
    return out
