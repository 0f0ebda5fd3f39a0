"""FUSELOC query side: fused 2D-3D matching against the codebook, then RANSAC-PnP.

light: each query keypoint's descriptor is fused with the query's own truncated global
    descriptor; heavy: with the truncated global descriptor of the query's nearest database
    image (by global descriptor, over `codebook.db_global`), or with each of its `candidates`
    nearest ones (beyond the paper, which uses one): one fused matching per candidate, then
    either one RANSAC-PnP per candidate with the best verified pose winning ("best") or one
    RANSAC-PnP over the union of the candidates' matches ("merged"). Both use the codebook's own
    `Fuser` (its FusionConfig and truncation state), so query descriptors go through exactly the
    transform the map was built with. With lambda = 1 both reduce to local-only matching.

    >>> localizer = Localizer(codebook, localizer_preset("heavy"))        # doctest: +SKIP
    >>> result = localizer.localize(image, camera, "query.jpg")          # doctest: +SKIP

Images are encoded by the map's own `QueryEncoder` (built from the codebook on first use), so
query descriptors come from exactly the extractors and fitted state the database used.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
import pycolmap

from ..core.codebook import Codebook
from ..core.errors import ConfigError, ShapeError, UnknownNameError
from ..core.features import LocalFeatures
from ..core.geometry import quat_wxyz
from ..core.results import LocalizationResult
from ..core.shapes import check_finite
from .codebook import codebook_fuser
from .covisibility import CovisibilityFilterConfig, PointVisibility
from .global_features.retrieval import RetrievalIndex
from .index import DescriptorIndex, IndexConfig, build_index
from .pose import PoseConfig, PoseEstimate, estimate_pose
from .query_encoder import QueryEncoder
from .verification import DEFAULT_VERIFICATION, Verdict, VerificationConfig, verify_pose

logger = logging.getLogger(__name__)

VARIANTS = ("light", "heavy")
#: How heavy's candidates become one pose: "best": one RANSAC-PnP per candidate, the pose with
#: the highest verification score wins (more inliers on a tie); "merged": one RANSAC-PnP over
#: the union of every candidate's 2D-3D matches.
CANDIDATE_MODES = ("best", "merged")


#: RANSAC-PnP of the direct matcher: 8 px in original pixels, calibrated on the Strecha scenes
#: (docs/benchmark.md); PoseLib's own 12 px default lets more wrong poses through. Samples
#: drawn best descriptor distance first (PROSAC) and at most 10^4 iterations: on the rendered
#: city's 1-NN matches (a few per cent inliers) this keeps every query that 10^5 uniform
#: iterations localize, at a fraction of the time of the queries that cannot be localized
#: (bench/pnp_tail.py).
LOCALIZER_POSE = PoseConfig(max_reproj_error=8.0, max_iterations=10_000, progressive_sampling=True)


@dataclass(frozen=True)
class LocalizerConfig:
    """How a query is localized against a codebook: one configuration for `fuseloc localize`,
    `fuseloc run`, `fuseloc batch localize`, the service and the benchmarks.

    variant: "light" | "heavy". ratio: Lowe's ratio test on L2 distances to the two nearest
    codebook points (k=2 search; None: plain nearest neighbour, as in the paper).
    covisibility: vote the matches down to those the best-supported database views observe
    before RANSAC (`pipeline.covisibility`; None: every match goes to RANSAC, as in the paper).
    index: the FAISS index; pose: RANSAC-PnP.
    verification: the score every pose gets and the threshold it must reach to be returned
    (`pipeline.verification`; None: every RANSAC pose is returned, unscored).
    candidates: heavy only: the database images, nearest first by global descriptor, whose
    truncated global descriptor is fused in (1: the paper's nearest one; light has one
    candidate, its own global descriptor, and ignores it); candidate_mode: how they become one
    pose (CANDIDATE_MODES).
    """

    variant: str = "light"
    ratio: float | None = None
    covisibility: CovisibilityFilterConfig | None = None
    index: IndexConfig = field(default_factory=IndexConfig)
    pose: PoseConfig = field(default_factory=lambda: LOCALIZER_POSE)
    verification: VerificationConfig | None = DEFAULT_VERIFICATION
    candidates: int = 1
    candidate_mode: str = "best"

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise UnknownNameError("localizer variant", self.variant, VARIANTS)
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, (int, np.integer)) \
                or self.candidates < 1:
            raise ConfigError(f"LocalizerConfig.candidates must be an integer >= 1 (database images heavy "
                              f"fuses with, nearest first), got {self.candidates!r}")
        object.__setattr__(self, "candidates", int(self.candidates))
        if self.candidate_mode not in CANDIDATE_MODES:
            raise UnknownNameError("heavy candidate mode", self.candidate_mode, CANDIDATE_MODES)
        if self.ratio is not None and not 0 < self.ratio <= 1:
            raise ConfigError(f"LocalizerConfig.ratio must be in (0, 1], got {self.ratio}")

    def replace(self, **changes) -> "LocalizerConfig":
        return replace(self, **changes)

    def for_variant(self, variant: str) -> "LocalizerConfig":
        """The same settings for the other variant (the service serves both from one config)."""
        return replace(self, variant=variant)


def _presets() -> dict[str, LocalizerConfig]:
    covis10 = CovisibilityFilterConfig(top_images=10)
    settings = {
        "": {},
        "-ratio": {"ratio": 0.9},
        # the covisibility vote before RANSAC: same recall, far fewer wrong poses and 3-8x less
        # PnP time on the rendered city (docs/benchmark.md)
        "-covis": {"covisibility": covis10},
        # the fastest point measured at unchanged recall (bench/query_speed.py): vote on the top
        # 3 images, IVF visiting 4 cells (maps above 10k points; smaller ones are searched exactly)
        "-fast": {"covisibility": CovisibilityFilterConfig(top_images=3), "index": IndexConfig(nprobe=4)},
        # city-scale serving (10^4+ points, ~10 % inliers): IVF visiting 12 cells, the vote on
        # the top 10 views (RANSAC capped at 10^4 iterations, as every preset's since PROSAC)
        "-city": {"covisibility": covis10, "index": IndexConfig(kind="ivf-flat", nprobe=12)},
    }
    return {f"{v}{suffix}": LocalizerConfig(variant=v, **kw) for suffix, kw in settings.items() for v in VARIANTS}


#: Named localizer configurations: `fuseloc localize --localizer NAME`, the pipeline presets
#: (`fuseloc-NAME`), the serve presets and the benchmarks all take theirs from this table.
LOCALIZER_PRESETS: dict[str, LocalizerConfig] = _presets()


def localizer_preset(name: str, **overrides) -> LocalizerConfig:
    """The named LocalizerConfig with `overrides` replacing fields. Raises UnknownNameError."""
    if name not in LOCALIZER_PRESETS:
        raise UnknownNameError("localizer preset", name, LOCALIZER_PRESETS)
    return replace(LOCALIZER_PRESETS[name], **overrides)


def localizer_preset_name(config: LocalizerConfig) -> str | None:
    """The preset `config` is, ignoring thread counts (None for a custom configuration)."""
    plain = replace(config, index=replace(config.index, num_threads=None))
    return next((n for n, c in LOCALIZER_PRESETS.items() if c == plain), None)


def match_to_codebook(index: DescriptorIndex, descriptors: np.ndarray, ratio: float | None,
                      with_distances: bool = False):
    """Nearest codebook point per descriptor `[N x D]` -> (query rows `[K]`, codebook rows `[K]`),
    and with `with_distances` their squared distances `[K]` too (RANSAC's sampling priority).

    With `ratio`, a match is kept only if its distance is below `ratio` times the distance to
    the second nearest point (squared distances compared against ratio^2).
    """
    k = 1 if ratio is None else 2
    dist, ids = index.search(descriptors, k)
    keep = ids[:, 0] >= 0
    if ratio is not None:
        keep &= dist[:, 0] < (ratio * ratio) * dist[:, 1]  # no second neighbour: inf, kept
    rows = np.flatnonzero(keep)
    if with_distances:
        return rows, ids[rows, 0], dist[rows, 0]
    return rows, ids[rows, 0]


def failure(name: str, variant: str, reason: str, **kw) -> LocalizationResult:
    logger.debug("%s not localized: %s", name, reason)
    return LocalizationResult(name=name, cam_from_world=None, variant=variant, reason=reason, **kw)


def pose_result(name: str, variant: str, estimate: PoseEstimate | None, num_matches: int,
                pose_config: PoseConfig, timings: dict, info: dict,
                verdict: Verdict | None = None) -> LocalizationResult:
    """The LocalizationResult for an `estimate_pose` outcome (None -> failure with its reason)
    and its verification `verdict` (`verify_pose`; a refused pose -> failure with the verdict's
    reason, the score, and the pose kept in info["verification"]["pose"] for precision-recall
    curves; None: no verification)."""
    if estimate is None:
        if num_matches < pose_config.min_inliers:
            reason = f"too few 2D-3D matches: {num_matches} < min_inliers={pose_config.min_inliers}"
        else:
            reason = f"RANSAC-PnP kept fewer than min_inliers={pose_config.min_inliers} inliers of {num_matches}"
        return failure(name, variant, reason, num_matches=num_matches, timings=timings, info=info)
    info = {**info, "pose": estimate.info}
    score = None
    if verdict is not None:
        score, info["verification"] = verdict.score, verdict.to_info()
        if not verdict.passed:
            info["verification"]["pose"] = pose_to_info(estimate.cam_from_world)
            return failure(name, variant, verdict.reason, num_matches=num_matches, num_inliers=estimate.num_inliers,
                           timings=timings, info=info, score=score)
    return LocalizationResult(name=name, cam_from_world=estimate.cam_from_world, num_matches=num_matches,
                              num_inliers=estimate.num_inliers, timings=timings, variant=variant, info=info,
                              score=score)


def pose_to_info(cam_from_world: pycolmap.Rigid3d) -> dict:
    """A pose as JSON: {"qvec": [qw, qx, qy, qz], "tvec": [tx, ty, tz]} (world-to-camera)."""
    return {"qvec": [float(v) for v in quat_wxyz(cam_from_world.rotation)],
            "tvec": [float(v) for v in cam_from_world.translation]}


def localize_image(localizer, image: np.ndarray, camera: pycolmap.Camera, name: str) -> LocalizationResult:
    """Image `[H x W x 3]` uint8 RGB -> `localizer.localize_features(local, global, camera, name)`
    through `localizer.encoder` (a QueryEncoder), both extractions timed ("extract", "global");
    the `localize` of every localizer (Localizer, hloc's)."""
    encoded = localizer.encoder.encode(image)
    result = localizer.localize_features(encoded.local, encoded.global_desc, camera, name)
    result.timings = {**encoded.timings, **result.timings}
    return result


class Localizer:
    """Localizes query images against a codebook. The index is built once, here (or passed in).

    With `config.covisibility`, the point-to-image incidence comes from `visibility` or, when
    None, from the COLMAP model the codebook records (`meta["local_features"]["model"]`)."""

    def __init__(self, codebook: Codebook, config: LocalizerConfig = LocalizerConfig(), *,
                 encoder: QueryEncoder | None = None, index: DescriptorIndex | None = None,
                 visibility: PointVisibility | None = None):
        self.codebook, self.config = codebook, config
        self._encoder = encoder
        self.fuser = codebook_fuser(codebook)
        if self.fuser.truncation.out_dim != codebook.dim:
            raise ShapeError(f"codebook descriptors have dimension {codebook.dim} but its truncation "
                             f"produces {self.fuser.truncation.out_dim}")
        if config.variant == "heavy" and len(codebook.db_global) == 0:
            raise ShapeError("heavy variant: the codebook holds no database global descriptors")
        if config.variant == "heavy" and config.candidates > len(codebook.db_global):
            raise ConfigError(f"heavy variant: {config.candidates} candidates asked for, but the codebook holds "
                              f"only {len(codebook.db_global)} database images")
        if index is not None and (index.dim != codebook.dim or len(index) != codebook.num_points):
            raise ShapeError(f"index {index} does not belong to a codebook of "
                             f"{codebook.num_points} x {codebook.dim}")
        self.index = index if index is not None else build_index(codebook.descriptors, config.index)
        self.retrieval = RetrievalIndex(codebook.db_global) if config.variant == "heavy" else None
        self.visibility = None
        if config.covisibility is not None:
            if visibility is None:
                visibility = PointVisibility.from_codebook(codebook)
            if visibility.num_points != codebook.num_points or visibility.num_images != len(codebook.db_image_names):
                raise ShapeError(f"visibility of {visibility.num_points} points / {visibility.num_images} images "
                                 f"does not belong to a codebook of {codebook.num_points} / "
                                 f"{len(codebook.db_image_names)}")
            self.visibility = visibility

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def encoder(self) -> QueryEncoder:
        """The map's query encoder (built from the codebook on first use: ConfigError when the
        codebook does not record its extractors)."""
        if self._encoder is None:
            self._encoder = QueryEncoder.from_codebook(self.codebook)
        return self._encoder

    def localize(self, image: np.ndarray, camera: pycolmap.Camera, name: str) -> LocalizationResult:
        """Image `[H x W x 3]` uint8 RGB -> LocalizationResult (extraction timed too)."""
        return localize_image(self, image, camera, name)

    def localize_features(self, local: LocalFeatures, global_desc: np.ndarray, camera: pycolmap.Camera,
                          name: str) -> LocalizationResult:
        """Precomputed query features: local `[N x D]` keypoints/descriptors, global `[G]`."""
        return self.localize_fused([self.fuse_query(local, global_desc, camera, name)])[0]

    def fuse_query(self, local: LocalFeatures, global_desc: np.ndarray, camera: pycolmap.Camera,
                   name: str) -> "FusedQuery":
        """Validate one query (ShapeError / FuseLocError on bad input) and fuse its descriptors:
        the part before the codebook search, so that callers (the service's dynamic batches)
        can search many queries at once with `localize_fused`."""
        variant, timings, info = self.config.variant, {}, {"index": self.index.kind}
        if local.dim != self.codebook.dim:
            raise ShapeError(f"query {name}: local descriptors have dimension {local.dim}, "
                             f"the codebook {self.codebook.dim} (another local feature?)")
        check_finite(f"query {name} local descriptors", local.descriptors)
        check_finite(f"query {name} keypoints", local.keypoints)
        global_desc = check_finite(f"query {name} global descriptor", np.asarray(global_desc, np.float32))
        if global_desc.ndim != 1 or len(global_desc) != self.fuser.truncation.in_dim:
            raise ShapeError(f"query {name}: global descriptor has shape {list(global_desc.shape)}, "
                             f"the codebook expects [{self.fuser.truncation.in_dim}]")

        candidates = 1
        if variant == "heavy":
            t = time.perf_counter()
            candidates = self.config.candidates
            nearest, sims = self.retrieval.search(global_desc[None], candidates)
            j = int(nearest[0, 0])
            info.update(retrieved=str(self.codebook.db_image_names[j]), retrieved_similarity=float(sims[0, 0]))
            if candidates > 1:
                info["candidates"] = [str(self.codebook.db_image_names[i]) for i in nearest[0]]
            globals_ = self.codebook.db_global[nearest[0]]
            timings["retrieval"] = time.perf_counter() - t
        else:
            globals_ = global_desc[None]
        info["num_keypoints"] = len(local)
        t = time.perf_counter()
        # one fused set per candidate, stacked: the codebook search treats them as one query
        fused = np.concatenate([self.fuser(local.descriptors, g) for g in globals_]) if len(local) else None
        timings["fuse"] = time.perf_counter() - t
        return FusedQuery(name, camera, local.keypoints, fused, timings, info, candidates)

    def matches(self, local: LocalFeatures, global_desc: np.ndarray, camera: pycolmap.Camera,
                name: str = "query") -> tuple[np.ndarray, np.ndarray]:
        """The 2D-3D matches of one query before RANSAC (figures, diagnostics): (keypoints
        `[K x 2]`, map points `[K x 3]`), through exactly the path `localize_features` takes."""
        q = self.fuse_query(local, global_desc, camera, name)
        if q.fused is None:
            return np.zeros((0, 2), np.float32), np.zeros((0, 3))
        (matches,) = self.search_fused([q])
        selected = np.concatenate(self.candidate_matches(q, matches.rows, matches.points, {}))
        return q.keypoints[matches.rows[selected] % len(q.keypoints)], self.codebook.xyz[matches.points[selected]]

    def candidate_matches(self, query: "FusedQuery", rows: np.ndarray, points: np.ndarray,
                          info: dict) -> list[np.ndarray]:
        """The RANSAC inputs of one query from its searched rows `[K]` (into the stacked fused
        sets of `fuse_query`: keypoint = row % N) and codebook rows `[K]`, as positions into
        them: one selection per candidate ("best"), or one of the union of them ("merged"),
        each after the covisibility vote. With one candidate: what `filter_matches` keeps."""
        n, k = len(query.keypoints), query.candidates
        if k == 1:
            selections = [np.arange(len(rows))]
        elif self.config.candidate_mode == "merged":
            # a keypoint matched to the same point through several candidates counts once
            _, first = np.unique(np.stack([rows % n, points], axis=1), axis=0, return_index=True)
            selections = [np.sort(first)]
        else:
            which = rows // n
            selections = [np.flatnonzero(which == c) for c in range(k)]
        out = []
        for sel in selections:
            keep = self._vote(points[sel], info if len(selections) == 1 else {})
            out.append(sel if keep is None else sel[keep])
        return out

    def filter_matches(self, rows: np.ndarray, points: np.ndarray, info: dict) -> tuple[np.ndarray, np.ndarray]:
        """Query rows `[K]` and codebook rows `[K]` after the covisibility vote (unchanged
        without one); records how many were kept in `info`."""
        keep = self._vote(points, info)
        return (rows, points) if keep is None else (rows[keep], points[keep])

    def _vote(self, points: np.ndarray, info: dict) -> np.ndarray | None:
        """The covisibility vote's keep mask `[K]` over codebook rows `[K]` (None: all kept)."""
        cov = self.config.covisibility
        if cov is None:
            return None
        keep = self.visibility.filter(points, cov.top_images)
        if keep.sum() < cov.min_matches:
            return None
        info["covisibility_kept"] = int(keep.sum())
        return keep

    def localize_fused(self, queries: "list[FusedQuery]") -> list[LocalizationResult]:
        """Queries from `fuse_query` -> one LocalizationResult each: `search_fused` (ONE index
        call for all, the batch's search time is each query's "search" timing) then
        `estimate_fused` per query. Row by row this is the same search, so each result equals
        its query localized alone."""
        return [self.estimate_fused(q, m) for q, m in zip(queries, self.search_fused(queries))]

    def search_fused(self, queries: "list[FusedQuery]") -> "list[FusedMatches | None]":
        """The codebook search of a batch of queries in one index call -> their 2D-3D matches
        (None for a query without keypoints). Callers may then run `estimate_fused` per query
        concurrently (the service answers each query as soon as its own pose is done)."""
        todo = [k for k, q in enumerate(queries) if q.fused is not None and len(q.fused)]
        out: list[FusedMatches | None] = [None] * len(queries)
        if not todo:
            return out
        t = time.perf_counter()
        fused = [queries[k].fused for k in todo]
        rows, points, dist = match_to_codebook(self.index, np.concatenate(fused), self.config.ratio, True)
        t_search = time.perf_counter() - t
        bounds = np.cumsum([0] + [len(f) for f in fused])
        for j, k in enumerate(todo):  # split the concatenated matches back per query
            lo, hi = np.searchsorted(rows, bounds[j]), np.searchsorted(rows, bounds[j + 1])
            out[k] = FusedMatches(rows[lo:hi] - bounds[j], points[lo:hi], t_search, len(queries), dist[lo:hi])
        return out

    def estimate_fused(self, query: "FusedQuery", matches: "FusedMatches | None") -> LocalizationResult:
        """One query's matches from `search_fused` -> covisibility vote -> RANSAC-PnP ->
        verification -> result."""
        variant, timings, info = self.config.variant, dict(query.timings), dict(query.info)
        if matches is None:
            return failure(query.name, variant, "no keypoints in the query image", timings=timings, info=info)
        rows, points = matches.rows, matches.points
        timings["search"] = matches.search_time
        if matches.batch_size > 1:
            info["batch_size"] = matches.batch_size
        num_matches, n = len(rows), len(query.keypoints)
        t = time.perf_counter()
        sets = self.candidate_matches(query, rows, points, info)
        if self.visibility is not None:
            timings["covisibility"] = time.perf_counter() - t
        # each candidate's 2D-3D matches before the vote (what num_matches counts)
        searched = np.bincount(rows // n, minlength=len(sets)) if len(sets) > 1 else [num_matches]
        timings["pose"] = timings["verify"] = 0.0
        outcomes = []  # (estimate, verdict, matches) per candidate
        for c, sel in enumerate(sets):
            t = time.perf_counter()
            points2D, points3D = query.keypoints[rows[sel] % n], self.codebook.xyz[points[sel]]
            priority = matches.distances[sel] if matches.distances is not None else None
            estimate = estimate_pose(points2D, points3D, query.camera, self.config.pose, priority)
            timings["pose"] += time.perf_counter() - t
            t = time.perf_counter()
            verdict = verify_pose(estimate, points2D, points3D, query.camera, self.config.pose.max_reproj_error,
                                  self.config.verification)
            timings["verify"] += time.perf_counter() - t
            outcomes.append((estimate, verdict, int(searched[c])))
        if len(outcomes) == 1:
            estimate, verdict, _ = outcomes[0]
            if query.candidates > 1:  # merged: the union of the candidates' matches went to RANSAC
                info["merged_matches"] = len(sets[0])
            return pose_result(query.name, variant, estimate, num_matches, self.config.pose, timings, info, verdict)
        best = max(range(len(outcomes)), key=lambda c: candidate_rank(*outcomes[c][:2], -c))
        estimate, verdict, best_matches = outcomes[best]
        names = info.get("candidates", [None] * len(outcomes))
        info["candidate_poses"] = [
            {"image": names[c], "matches": m, "kept": len(sets[c]), "inliers": e.num_inliers if e is not None else 0,
             "score": v.score if v is not None else None, "pose": pose_to_info(e.cam_from_world) if e else None}
            for c, (e, v, m) in enumerate(outcomes)]
        info["winner"] = names[best]
        return pose_result(query.name, variant, estimate, best_matches, self.config.pose, timings, info, verdict)


def candidate_rank(estimate: PoseEstimate | None, verdict: Verdict | None, tie: int = 0) -> tuple:
    """Sort key of one candidate's pose (higher wins): a pose beats no pose, then the higher
    verification score (the operating point's measure of a right pose), then more inliers, then
    `tie` (the caller passes minus the retrieval rank: the nearer database image)."""
    if estimate is None:
        return (0, 0.0, 0, tie)
    return (1, verdict.score if verdict is not None else 0.0, estimate.num_inliers, tie)


@dataclass
class FusedMatches:
    """One query's 2D-3D matches from `Localizer.search_fused`: query rows `[K]`, codebook rows
    `[K]`, the time of the (batched) search and how many queries shared it, and the matches'
    squared descriptor distances `[K]` (RANSAC's sampling priority; None: unranked)."""

    rows: np.ndarray
    points: np.ndarray
    search_time: float
    batch_size: int
    distances: np.ndarray | None = None


@dataclass
class FusedQuery:
    """One validated query ready for the codebook search (`Localizer.fuse_query`).

    keypoints `[N x 2]` (COLMAP pixels); fused `[C N x D]` float32 fused descriptors, one `[N x
    D]` block per candidate global descriptor (C = `candidates`: 1 for light and the paper's
    heavy; None when the query has no keypoints); timings/info so far (retrieval, fusion)."""

    name: str
    camera: pycolmap.Camera
    keypoints: np.ndarray
    fused: np.ndarray | None
    timings: dict
    info: dict
    candidates: int = 1
