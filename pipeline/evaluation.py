"""Scoring estimated query poses against ground truth (Cambridge / visuallocalization.net style).

One error definition is used everywhere: the translation error is the distance between the
estimated and true camera centres (metres, in the map's units) and the rotation error the angle of
R_est R_gt^T (degrees). A query without an estimate (missing, or None) is a failure with
infinite error: it never borrows another pose, and it counts in every recall and median.

Recall is over all queries; precision is over the returned poses: the share of localized
queries within the coarse threshold (5 m, 10 deg, `PRECISION_THRESHOLD`), because a returned
pose is a promise. With verification scores in the records, `score_curve` gives precision and
recall for every threshold on the score (`pipeline.verification`).
"""
from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from ..core.errors import FuseLocError
from ..core.geometry import pose_error
from ..core.results import LocalizationResult
from ..core.shapes import check_shape

logger = logging.getLogger(__name__)

# (metres, degrees): the visuallocalization.net benchmark's high / medium / coarse precision.
DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))

# (metres, degrees): a returned pose within it is right; `Evaluation.precision` is the share of those.
PRECISION_THRESHOLD: tuple[float, float] = (5.0, 10.0)

# How `Evaluation.to_dict` writes numbers JSON cannot hold: infinity (a failure's error, or a
# median dominated by failures) as this string; undefined values (a median over zero localized
# queries) as null.
JSON_INF = "inf"


def threshold_label(t_m: float, r_deg: float) -> str:
    """'0.25m/2°', as visuallocalization.net writes its thresholds."""
    return f"{t_m:g}m/{r_deg:g}°"


def _check_thresholds(thresholds) -> tuple[tuple[float, float], ...]:
    out = []
    for th in thresholds:
        try:
            t, r = (float(v) for v in th)
        except (TypeError, ValueError):
            raise FuseLocError(f"threshold must be a pair (metres, degrees), got {th!r}") from None
        if not (t > 0 and r > 0 and math.isfinite(t) and math.isfinite(r)):
            raise FuseLocError(f"threshold must be positive and finite, got ({t}, {r})")
        out.append((t, r))
    if not out:
        raise FuseLocError("at least one (metres, degrees) threshold is needed")
    return tuple(out)


def _median(x: np.ndarray) -> float:
    """Median that is NaN (undefined) for no values; infinities are kept (failures)."""
    return float(np.median(x)) if len(x) else math.nan


def _summary(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "total": float(np.sum(x))}


def record_stats(records: Sequence[LocalizationResult]) -> dict[str, dict[str, float]]:
    """Aggregate per-query records: {"num_matches"|"num_inliers"|"time_<stage>": {mean, median,
    total}}. Counts are over all records; a stage's times over the records that timed it."""
    if not records:
        return {}
    stats = {
        "num_matches": _summary(np.array([r.num_matches for r in records], dtype=np.float64)),
        "num_inliers": _summary(np.array([r.num_inliers for r in records], dtype=np.float64)),
    }
    stages = sorted({s for r in records for s in r.timings})
    for s in stages:
        stats[f"time_{s}"] = _summary(np.array([r.timings[s] for r in records if s in r.timings]))
    return stats


def _encode(x: float):
    if math.isnan(x):
        return None
    if math.isinf(x):
        return JSON_INF if x > 0 else "-" + JSON_INF
    return x


def _decode(x) -> float:
    if x is None:
        return math.nan
    if isinstance(x, str):
        return float(x)  # "inf" / "-inf"
    return float(x)


@dataclass(frozen=True, eq=False)  # eq would compare arrays elementwise
class Evaluation:
    """Scores of one query set. Per-query arrays `[N]` are aligned to `names` (sorted).

    translation_errors_m / rotation_errors_deg: inf for failures. recall[k]: fraction of all
    queries within thresholds[k] (error <= metres AND <= degrees). Medians over all queries
    count failures as infinite (so they are inf once half the queries fail); the *_localized
    medians are over localized queries only (NaN when none is).
    precision: share of localized queries within PRECISION_THRESHOLD (NaN when none is);
    precision_per_threshold[k]: within thresholds[k].
    record_stats: see `record_stats`, empty when no records were given.
    scores: `[N]` verification score per query (NaN where none was scored), or None when the
    records carry no scores (or none were given).
    """

    names: tuple[str, ...]
    translation_errors_m: np.ndarray
    rotation_errors_deg: np.ndarray
    localized: np.ndarray
    thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS
    record_stats: dict[str, dict[str, float]] = field(default_factory=dict)
    scores: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.names)
        for attr, dtype in (("translation_errors_m", np.float64), ("rotation_errors_deg", np.float64),
                            ("localized", bool), ("scores", np.float64)):
            if getattr(self, attr) is None:
                continue
            a = np.array(getattr(self, attr), dtype=dtype)  # a private, read-only copy
            check_shape(attr, a, (n,))
            a.flags.writeable = False
            object.__setattr__(self, attr, a)
        if list(self.names) != sorted(self.names):
            raise FuseLocError("Evaluation.names must be sorted")

    @property
    def num_queries(self) -> int:
        return len(self.names)

    @property
    def num_localized(self) -> int:
        return int(np.count_nonzero(self.localized))

    @property
    def recall(self) -> tuple[float, ...]:
        t, r = self.translation_errors_m, self.rotation_errors_deg
        return tuple(float(np.mean((t <= tt) & (r <= rr))) for tt, rr in self.thresholds)

    @property
    def recall_percent(self) -> tuple[float, ...]:
        return tuple(100.0 * v for v in self.recall)

    def _within(self, threshold: tuple[float, float]) -> np.ndarray:
        return (self.translation_errors_m <= threshold[0]) & (self.rotation_errors_deg <= threshold[1])

    @property
    def precision(self) -> float:
        """Share of the returned poses within PRECISION_THRESHOLD (NaN when none was returned)."""
        n = self.num_localized
        return float(np.count_nonzero(self._within(PRECISION_THRESHOLD) & self.localized)) / n if n else math.nan

    @property
    def precision_per_threshold(self) -> tuple[float, ...]:
        n = self.num_localized
        return tuple(float(np.count_nonzero(self._within(th) & self.localized)) / n if n else math.nan
                     for th in self.thresholds)

    @property
    def num_wrong(self) -> int:
        """Returned poses outside PRECISION_THRESHOLD."""
        return int(np.count_nonzero(self.localized & ~self._within(PRECISION_THRESHOLD)))

    @property
    def median_translation_error_m(self) -> float:
        return _median(self.translation_errors_m)

    @property
    def median_rotation_error_deg(self) -> float:
        return _median(self.rotation_errors_deg)

    @property
    def median_translation_error_localized_m(self) -> float:
        return _median(self.translation_errors_m[self.localized])

    @property
    def median_rotation_error_localized_deg(self) -> float:
        return _median(self.rotation_errors_deg[self.localized])

    def error_of(self, name: str) -> tuple[float, float]:
        """(translation_error_m, rotation_error_deg) of one query."""
        i = bisect.bisect_left(self.names, name)
        if i >= len(self.names) or self.names[i] != name:
            raise FuseLocError(f"query {name!r} is not in this evaluation")
        return float(self.translation_errors_m[i]), float(self.rotation_errors_deg[i])

    def to_dict(self) -> dict:
        """JSON-safe summary plus per-query errors. Infinity is written as the string "inf"
        (`JSON_INF`), undefined values (NaN) as null; `from_dict` reverses both."""
        return {
            "num_queries": self.num_queries,
            "num_localized": self.num_localized,
            "thresholds": [{"translation_m": t, "rotation_deg": r, "label": threshold_label(t, r)}
                           for t, r in self.thresholds],
            "recall": list(self.recall),
            "recall_percent": list(self.recall_percent),
            "precision_threshold": {"translation_m": PRECISION_THRESHOLD[0], "rotation_deg": PRECISION_THRESHOLD[1],
                                    "label": threshold_label(*PRECISION_THRESHOLD)},
            "precision": _encode(self.precision),
            "precision_per_threshold": [_encode(v) for v in self.precision_per_threshold],
            "num_wrong": self.num_wrong,
            "median_translation_error_m": _encode(self.median_translation_error_m),
            "median_rotation_error_deg": _encode(self.median_rotation_error_deg),
            "median_translation_error_localized_m": _encode(self.median_translation_error_localized_m),
            "median_rotation_error_localized_deg": _encode(self.median_rotation_error_localized_deg),
            "record_stats": {k: {m: _encode(v) for m, v in d.items()} for k, d in self.record_stats.items()},
            "queries": [
                {"name": n, "localized": bool(ok), "translation_error_m": _encode(float(t)),
                 "rotation_error_deg": _encode(float(r)),
                 **({} if self.scores is None else {"score": _encode(float(self.scores[i]))})}
                for i, (n, ok, t, r) in enumerate(zip(self.names, self.localized,
                                                      self.translation_errors_m, self.rotation_errors_deg))
            ],
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "Evaluation":
        """Rebuild from `to_dict()` output (e.g. a summary.json) to compare or re-plot runs."""
        try:
            q = sorted(d["queries"], key=lambda e: e["name"])
            return cls(
                names=tuple(e["name"] for e in q),
                translation_errors_m=np.array([_decode(e["translation_error_m"]) for e in q], dtype=np.float64),
                rotation_errors_deg=np.array([_decode(e["rotation_error_deg"]) for e in q], dtype=np.float64),
                localized=np.array([bool(e["localized"]) for e in q], dtype=bool),
                thresholds=_check_thresholds((th["translation_m"], th["rotation_deg"]) for th in d["thresholds"]),
                record_stats={k: {m: _decode(x) for m, x in v.items()} for k, v in d.get("record_stats", {}).items()},
                scores=(np.array([_decode(e.get("score")) for e in q], dtype=np.float64)
                        if any("score" in e for e in q) else None),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise FuseLocError(f"not an evaluation summary: {type(e).__name__}: {e}") from None

    def format_table(self, label: str | None = None) -> str:
        """A plain-text report: medians ('cm / deg', metres from 1 m) and the
        visuallocalization.net recall row ('0.25m/2°  0.5m/5°  5m/10°')."""
        return format_comparison({label or "result": self})


def format_pose_error(t_m: float, r_deg: float, template: str | None = None) -> str:
    """A (translation m, rotation deg) error as text, degrees with 2 decimals, "inf" for failures,
    "n/a" for NaN (nothing to measure). Without `template`: "4.2 cm / 0.15°" below a metre,
    "123.73 m / 2.00°" from one up (a city's wrong poses are hundreds of metres off, which reads
    badly in cm). A `template` ("{t}/{r}") places the two, the translation in centimetres."""
    if math.isnan(t_m):
        return "n/a"
    r = "inf" if math.isinf(r_deg) else f"{r_deg:.2f}"
    if template is not None:
        return template.format(t="inf" if math.isinf(t_m) else f"{100 * t_m:.1f}", r=r)
    if math.isinf(t_m):
        return f"inf / {r}°"
    return f"{100 * t_m:.1f} cm / {r}°" if t_m < 1.0 else f"{t_m:.2f} m / {r}°"


def format_comparison(evaluations: Mapping[str, Evaluation]) -> str:
    """One row per method (e.g. FUSELOC light, local-only, hloc): localized count, precision (%
    of the returned poses within PRECISION_THRESHOLD), medians over all queries and over
    localized ones ('cm / deg', metres from 1 m), and recall (%) at each threshold.
    Methods may use different thresholds only if each keeps its own columns: all must match."""
    if not evaluations:
        raise FuseLocError("nothing to format: no evaluations")
    thresholds = next(iter(evaluations.values())).thresholds
    if any(e.thresholds != thresholds for e in evaluations.values()):
        raise FuseLocError("evaluations use different thresholds; compare them separately")
    heads = ["method", "localized", "precision", "median (all)", "median (localized)"]
    heads += [threshold_label(t, r) for t, r in thresholds]
    rows = []
    for label, e in evaluations.items():
        rows.append([
            label,
            f"{e.num_localized}/{e.num_queries}",
            "n/a" if math.isnan(e.precision) else f"{100 * e.precision:.1f}",
            format_pose_error(e.median_translation_error_m, e.median_rotation_error_deg),
            format_pose_error(e.median_translation_error_localized_m, e.median_rotation_error_localized_deg),
            *[f"{p:.1f}" for p in e.recall_percent],
        ])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    out = [line(heads), line(["-" * w for w in widths]), *(line(r) for r in rows)]
    stats = [(label, e.record_stats) for label, e in evaluations.items() if e.record_stats]
    for label, s in stats:
        times = "  ".join(f"{k[5:]} {v['mean'] * 1e3:.1f} ms" for k, v in s.items() if k.startswith("time_"))
        out.append(f"{label}: mean inliers {s['num_inliers']['mean']:.1f}, matches "
                   f"{s['num_matches']['mean']:.1f}" + (f"; mean time per query: {times}" if times else ""))
    out.append("recall: % of queries within both thresholds; failures count as infinite error; precision: % of the "
               f"localized queries within {threshold_label(*PRECISION_THRESHOLD)}")
    return "\n".join(out)


def estimates_from_records(records: Sequence[LocalizationResult]) -> dict[str, pycolmap.Rigid3d | None]:
    """{name: cam_from_world or None} from localization records; duplicated names are an error."""
    out: dict[str, pycolmap.Rigid3d | None] = {}
    dups = set()
    for r in records:
        if r.name in out:
            dups.add(r.name)
        out[r.name] = r.cam_from_world
    if dups:
        raise FuseLocError(f"records name the same query more than once: {_names_list(dups)}")
    return out


def _names_list(names, limit: int = 10) -> str:
    names = sorted(names)
    more = f" (and {len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(repr(n) for n in names[:limit]) + more


def evaluate(
    estimates: Mapping[str, pycolmap.Rigid3d | None],
    ground_truth: Mapping[str, pycolmap.Rigid3d],
    thresholds: Sequence[tuple[float, float]] = DEFAULT_THRESHOLDS,
    records: Sequence[LocalizationResult] | None = None,
) -> Evaluation:
    """Score `estimates` (cam_from_world per query name) against `ground_truth`.

    Every ground-truth query is scored: one missing from `estimates`, or mapped to None, is a
    failure (infinite error). Estimates or records for names that are not in the ground truth
    are an error (usually a naming mismatch such as basenames vs 'camera/name'), as are
    duplicated record names. `records` feed `record_stats` (matches, inliers, timings) and
    `scores` (when any record has a verification score); the poses scored are `estimates`.
    """
    thresholds = _check_thresholds(thresholds)
    if not ground_truth:
        raise FuseLocError("ground truth is empty: nothing to evaluate")
    unknown = set(estimates) - set(ground_truth)
    if unknown:
        raise FuseLocError(f"{len(unknown)} estimate(s) for queries not in the ground truth: {_names_list(unknown)}")
    if records is not None:
        estimates_from_records(records)  # checks for duplicates
        unknown = {r.name for r in records} - set(ground_truth)
        if unknown:
            raise FuseLocError(f"{len(unknown)} record(s) for queries not in the ground truth: {_names_list(unknown)}")

    no_gt = [n for n, p in ground_truth.items() if p is None]
    if no_gt:
        raise FuseLocError(f"ground truth has no pose (None) for {_names_list(no_gt)}")

    names = tuple(sorted(ground_truth))
    t_err = np.full(len(names), np.inf)
    r_err = np.full(len(names), np.inf)
    localized = np.zeros(len(names), dtype=bool)
    for i, name in enumerate(names):
        est = estimates.get(name)
        if est is None:
            continue
        t_err[i], r_err[i] = pose_error(est, ground_truth[name])
        if not (math.isfinite(t_err[i]) and math.isfinite(r_err[i])):
            # A NaN/inf pose is a bug upstream, not a failure to hide: it would read as "localized".
            raise FuseLocError(f"estimate or ground truth for {name!r} is not finite")
        localized[i] = True
    missing = len(names) - len(estimates)
    if missing:
        logger.info("%d of %d queries have no estimate: counted as failures", missing, len(names))
    scores = None
    if records is not None and any(r.score is not None for r in records):
        by_name = {r.name: r.score for r in records}
        scores = np.array([math.nan if by_name.get(n) is None else by_name[n] for n in names], dtype=np.float64)
    return Evaluation(names, t_err, r_err, localized, thresholds, record_stats(records or []), scores)


# ----------------------------------------------------------------------------- verification scores


def scored_pose(record: LocalizationResult) -> pycolmap.Rigid3d | None:
    """The pose a record's score was given to: the returned pose, or the one verification
    refused (kept in info["verification"]["pose"] by `pipeline.localize.pose_result`)."""
    if record.cam_from_world is not None:
        return record.cam_from_world
    refused = (record.info.get("verification") or {}).get("pose")
    if not refused:
        return None
    from ..core.geometry import rotation_from_wxyz

    return pycolmap.Rigid3d(rotation_from_wxyz(refused["qvec"]), np.asarray(refused["tvec"], dtype=np.float64))


@dataclass(frozen=True, eq=False)
class ScoreCurve:
    """Precision and recall of one run as the threshold on the verification score moves: at
    threshold s, a pose is returned when its score >= s. Built from every scored pose, refused
    ones included (`score_curve`), so one run at any threshold gives the whole curve.

    scores, translation_errors_m, rotation_errors_deg: `[M]` per scored pose; num_queries: all
    queries of the ground truth (the recall's denominator); thresholds: the recall's (metres,
    degrees) pairs; operating_threshold: the threshold the run used (None if unknown).
    """

    scores: np.ndarray
    translation_errors_m: np.ndarray
    rotation_errors_deg: np.ndarray
    num_queries: int
    thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS
    operating_threshold: float | None = None

    def at(self, score_threshold: float) -> tuple[float, tuple[float, ...], int]:
        """(precision, recall per threshold, poses returned) at `score_threshold`."""
        keep = self.scores >= score_threshold
        t, r = self.translation_errors_m[keep], self.rotation_errors_deg[keep]
        n = int(keep.sum())
        right = np.count_nonzero((t <= PRECISION_THRESHOLD[0]) & (r <= PRECISION_THRESHOLD[1]))
        recall = tuple(float(np.count_nonzero((t <= tt) & (r <= rr))) / self.num_queries for tt, rr in self.thresholds)
        return (right / n if n else math.nan), recall, n

    @property
    def score_thresholds(self) -> np.ndarray:
        """0 and every distinct score, ascending: the thresholds where the curve changes."""
        return np.unique(np.r_[0.0, self.scores])

    def threshold_for_precision(self, precision: float) -> float | None:
        """The lowest score threshold whose precision is at least `precision` (None: none is)."""
        for s in self.score_thresholds:
            p, _, _ = self.at(float(s))
            if not math.isnan(p) and p >= precision:
                return float(s)
        return None

    def to_dict(self) -> dict:
        """JSON-safe: the curve at each of `score_thresholds`."""
        points = [self.at(float(s)) for s in self.score_thresholds]
        return {
            "precision_threshold": threshold_label(*PRECISION_THRESHOLD),
            "operating_threshold": self.operating_threshold,
            "recall_thresholds": [threshold_label(t, r) for t, r in self.thresholds],
            "score_threshold": [float(s) for s in self.score_thresholds],
            "precision": [_encode(p) for p, _, _ in points],
            "recall": [list(r) for _, r, _ in points],
            "num_returned": [n for _, _, n in points],
        }


def score_curve(records: Sequence[LocalizationResult], ground_truth: Mapping[str, pycolmap.Rigid3d],
                thresholds: Sequence[tuple[float, float]] = DEFAULT_THRESHOLDS) -> ScoreCurve | None:
    """The ScoreCurve of localization `records` against `ground_truth` (None when no record
    carries a score). Records for queries not in the ground truth are an error."""
    unknown = {r.name for r in records} - set(ground_truth)
    if unknown:
        raise FuseLocError(f"{len(unknown)} record(s) for queries not in the ground truth: {_names_list(unknown)}")
    estimates_from_records(records)  # checks for duplicates
    scores, t_err, r_err, operating = [], [], [], set()
    for r in records:
        pose = scored_pose(r)
        if r.score is None or pose is None:
            continue
        t, rot = pose_error(pose, ground_truth[r.name])
        scores.append(float(r.score))
        t_err.append(t)
        r_err.append(rot)
        threshold = (r.info.get("verification") or {}).get("threshold")
        if threshold is not None:
            operating.add(float(threshold))
    if not scores:
        return None
    return ScoreCurve(np.array(scores), np.array(t_err), np.array(r_err), len(ground_truth),
                      _check_thresholds(thresholds), operating.pop() if len(operating) == 1 else None)
