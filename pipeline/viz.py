"""Quick-look pictures (PNG): error curves, maps seen from above, estimated against true query
positions on the map (`plot_query_map`), keypoints, and the paper's Figure 2 (matched map points
inside / outside the query's ground-truth frustum). The interactive 3D view is `pipeline.view_3d`.

Figures are drawn on `matplotlib.figure.Figure` objects with the Agg canvas, never through
pyplot, so importing this module changes no global backend and works without a display.
Every function takes the output path and returns the path it wrote.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap
from matplotlib import colormaps, patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..core.errors import FuseLocError, ShapeError
from ..core.geometry import camera_center, project, to_camera
from ..core.shapes import check_shape
from ..storage.images import read_image
from .evaluation import DEFAULT_THRESHOLDS, PRECISION_THRESHOLD, Evaluation, ScoreCurve, threshold_label
from .query_outcomes import NO_POSE, REJECTED, RIGHT, WRONG, QueryOutcomes

logger = logging.getLogger(__name__)

INSIDE_COLOR = "#1a9850"  # green: inside the ground-truth frustum
OUTSIDE_COLOR = "#d73027"  # red: outside
MAP_COLOR = "0.6"  # grey: map points and database cameras
MAX_PLOT_POINTS = 200_000  # map points drawn at most (a random, seeded subset beyond that)


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    # zlib level 1: photographs compress ~10x faster than at the default 6, for ~20% more bytes.
    fig.savefig(path, dpi=fig.dpi, pil_kwargs={"compress_level": 1})
    return path


def _as_image(image) -> np.ndarray:
    """A path or an `[H x W x 3]` / `[H x W]` array, as an array."""
    if isinstance(image, (str, Path)):
        return read_image(image)
    a = np.asarray(image)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ShapeError(f"image: expected [H x W x 3] or [H x W], got {list(a.shape)}")
    return a


def _image_axes(image: np.ndarray, width_in: float = 10.0) -> tuple[Figure, object]:
    """A figure sized to the image, with the image shown in COLMAP pixel coordinates (the
    top-left pixel covers [0, 1] x [0, 1], so its centre is (0.5, 0.5))."""
    h, w = image.shape[:2]
    fig = Figure(figsize=(width_in, width_in * h / w + 0.6), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    step = max(1, int(math.ceil(max(h, w) / 1200)))  # draw ~figure resolution (1000 px): speed
    ax.imshow(image[::step, ::step], extent=(0, w, h, 0), cmap="gray" if image.ndim == 2 else None,
              interpolation="antialiased")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    return fig, ax


def _marker_size(width: int) -> float:
    return max(4.0, 12.0 * width / 1000)


# ---------------------------------------------------------------------------------- error curves

def _cdf_axis(ax, evaluations, attr: str, marks: Sequence[float], unit: str, floor: float):
    """One cumulative curve per evaluation; errors below `floor` (e.g. exact poses) are drawn
    at the left edge so the axis stays readable."""
    errors = {label: getattr(e, attr) for label, e in evaluations.items()}
    finite = np.concatenate([x[np.isfinite(x)] for x in errors.values()])
    lo = max(floor, min([*marks, *finite]) / 2)
    hi = max([*marks, *finite]) * 2
    for (label, x), e in zip(errors.items(), evaluations.values()):
        ok = np.sort(np.clip(x[np.isfinite(x)], lo, None))
        y = 100.0 * np.arange(1, len(ok) + 1) / len(x)
        recall = "/".join(f"{p:.0f}" for p in e.recall_percent)
        ax.step(np.r_[lo, ok, hi], np.r_[0.0, y, y[-1] if len(y) else 0.0], where="post",
                label=f"{label}: {e.num_localized}/{e.num_queries} localized, recall {recall} %")
    for m in marks:
        ax.axvline(m, color="0.3", ls="--", lw=0.8)
        ax.text(m, 0.98, f"{m:g}{unit} ", transform=ax.get_xaxis_transform(), va="top", ha="right",
                rotation=90, fontsize=8, color="0.3")
    ax.set_xscale("log")
    ax.set_xlim(lo / 1.5, hi)  # a margin, so a step at the left edge (exact poses) shows
    ax.set_ylim(0, 100)
    ax.grid(True, which="major", alpha=0.3)
    ax.set_ylabel("queries with smaller error [%]")


def plot_error_cdf(evaluations: Mapping[str, Evaluation], path: str | Path, title: str | None = None) -> Path:
    """Cumulative translation and rotation error curves, one line per method (e.g. FUSELOC
    light, local-only, hloc), thresholds as dashed lines. Failures never reach the curve, so
    each curve plateaus at its localized fraction. Log error axes; zero errors are drawn at the
    left edge."""
    if not evaluations:
        raise FuseLocError("plot_error_cdf: no evaluations to plot")
    thresholds = sorted({th for e in evaluations.values() for th in e.thresholds})
    fig = Figure(figsize=(11, 5), dpi=100, layout="constrained")
    ax_t, ax_r = fig.subplots(1, 2)
    _cdf_axis(ax_t, evaluations, "translation_errors_m", sorted({t for t, _ in thresholds}), " m", 1e-4)
    _cdf_axis(ax_r, evaluations, "rotation_errors_deg", sorted({r for _, r in thresholds}), "°", 1e-3)
    ax_t.set_xlabel("translation error (camera centre distance) [m]")
    ax_r.set_xlabel("rotation error [deg]")
    fig.legend(*ax_t.get_legend_handles_labels(), loc="outside lower center", ncol=min(3, len(evaluations)),
               fontsize=8)
    first = next(iter(evaluations.values()))
    labels = ", ".join(threshold_label(t, r) for t, r in first.thresholds)
    fig.suptitle(title or f"Cumulative pose error over {first.num_queries} queries "
                          f"(recall at {labels}; failures never reach the curve)", fontsize=10)
    return _save(fig, path)


def plot_precision_recall(curves: Mapping[str, ScoreCurve], path: str | Path, title: str | None = None) -> Path:
    """Precision (returned poses within PRECISION_THRESHOLD) against recall, as the threshold on
    the verification score moves (`pipeline.evaluation.ScoreCurve`): one curve per method and
    recall threshold (solid: the finest, dashed: the coarsest), each run's operating threshold
    marked with a dot."""
    if not curves:
        raise FuseLocError("plot_precision_recall: no curves to plot")
    fig = Figure(figsize=(7.5, 5.5), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    top = 0.0
    for k, (label, c) in enumerate(curves.items()):
        color = f"C{k}"
        points = [c.at(float(s)) for s in c.score_thresholds]
        precision = 100.0 * np.array([p for p, _, _ in points])
        for j, style in ((0, "-"), (len(c.thresholds) - 1, "--")):
            recall = 100.0 * np.array([r[j] for _, r, _ in points])
            ax.plot(recall, precision, style, color=color, lw=1.2,
                    label=f"{label}, recall at {threshold_label(*c.thresholds[j])}")
            top = max(top, float(np.nanmax(recall, initial=0.0)))
            if c.operating_threshold is not None:
                p, r, _ = c.at(c.operating_threshold)
                ax.plot([100 * r[j]], [100 * p], "o", color=color, ms=6)
            if len(c.thresholds) == 1:
                break
    ax.set_xlabel("recall [% of all queries]")
    ax.set_ylabel(f"precision [% of returned poses within {threshold_label(*PRECISION_THRESHOLD)}]")
    ax.set_xlim(0, min(100.0, 1.15 * top + 5))  # the curves, not the recall nobody reaches
    ax.set_ylim(0, 101)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or "Precision-recall over the verification score threshold (dots: operating point)",
                 fontsize=10)
    return _save(fig, path)


# ---------------------------------------------------------------------------------- maps from above

def _axes_in_world(cam_from_world: pycolmap.Rigid3d) -> tuple[np.ndarray, np.ndarray]:
    """(camera 'up' = -y axis, viewing direction = +z axis) in world coordinates."""
    R = cam_from_world.rotation.matrix()
    return -R[1], R[2]


def topdown_axes(poses: Sequence[pycolmap.Rigid3d], up: np.ndarray | None = None,
                 points: np.ndarray | None = None) -> np.ndarray:
    """`[3 x 3]` rows (e1, e2, up): a right-handed frame whose first two axes are the map plane
    seen from above (e1 along the cameras' main spread).

    Without `up`: the axis of least variance of the camera centres, when it is clearly least
    (cameras spread over an area or an arc at about one height); otherwise (few cameras,
    cameras along one straight street) the mean camera up direction (-y in COLMAP). The sign is chosen so that the cameras
    are upright or look down, so the view is from above, not mirrored from below.
    """
    centres = np.array([camera_center(p) for p in poses]).reshape(-1, 3)
    cam_up = np.array([_axes_in_world(p)[0] for p in poses]).reshape(-1, 3)
    view = np.array([_axes_in_world(p)[1] for p in poses]).reshape(-1, 3)
    spread = centres if len(centres) >= 3 else (np.asarray(points, dtype=np.float64).reshape(-1, 3)
                                                if points is not None else centres)
    evals, evecs = (np.linalg.eigh(np.cov(spread.T)) if len(spread) >= 3
                    else (np.zeros(3), np.eye(3)))
    if up is None:
        planar = len(spread) >= 3 and evals[1] > 1e-2 * evals[2] and evals[0] < 0.25 * evals[1]
        if planar:
            up = evecs[:, 0]
        elif len(cam_up) and np.linalg.norm(cam_up.mean(0)) > 0.3:
            up = cam_up.mean(0)
        else:
            up = np.array([0.0, 0.0, 1.0])
        if len(cam_up) and np.dot(up, cam_up.mean(0) - view.mean(0)) < 0:
            up = -up
    up = np.asarray(up, dtype=np.float64)
    if up.shape != (3,) or not np.linalg.norm(up) > 0:
        raise ShapeError(f"up: expected a nonzero [3] vector, got {up!r}")
    up = up / np.linalg.norm(up)
    e1 = evecs[:, -1] - np.dot(evecs[:, -1], up) * up  # main spread, made horizontal
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def _subsample(points: np.ndarray, colors: np.ndarray | None, limit: int, seed: int = 0):
    """(points, colours) or a seeded random subset of `limit` of them, in their order."""
    if len(points) <= limit:
        return points, colors
    keep = np.sort(np.random.default_rng(seed).choice(len(points), limit, replace=False))
    return points[keep], None if colors is None else colors[keep]


def _robust_limits(ax, xy: np.ndarray, must_show: np.ndarray):
    """Axis limits covering the cameras and the bulk (1-99 %) of the points, so a few far
    outlier points do not shrink the map to a dot."""
    parts = [must_show.reshape(-1, 2)]
    if len(xy):
        parts.append(np.percentile(xy, [1, 99], axis=0))
    b = np.concatenate(parts)
    lo, hi = b.min(0), b.max(0)
    pad = 0.05 * max(hi - lo) + 1e-9
    # Replace the data limits (not fixed view limits, which 'datalim' would have to override):
    # the view then grows along one axis to fill the figure with square metres.
    ax.ignore_existing_data_limits = True
    ax.update_datalim([lo - pad, hi + pad])
    ax.autoscale_view(tight=True)
    ax.set_aspect("equal", adjustable="datalim")


def _model_arrays(reconstruction: pycolmap.Reconstruction):
    """(posed images [(image, camera)], points `[N x 3]`, colours `[N x 3]` in 0..1)."""
    images = [(im, reconstruction.cameras[im.camera_id]) for im in reconstruction.images.values() if im.has_pose]
    pts = list(reconstruction.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.float64).reshape(-1, 3) / 255.0
    return images, xyz, rgb


#: Frustum edges over `frustum_corners`' rows: apex to each corner, then the far rectangle.
FRUSTUM_EDGES = ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1))


def frustum_corners(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, depth: float) -> np.ndarray:
    """`[5 x 3]` world points: the camera centre, then the image corners (0, 0), (w, 0), (w, h),
    (0, h) seen at camera-frame depth `depth`."""
    corners = np.array([[0, 0], [camera.width, 0], [camera.width, camera.height], [0, camera.height]],
                       dtype=np.float64)
    rays = np.c_[camera.cam_from_img(corners), np.ones(4)] * depth
    R, t = cam_from_world.rotation.matrix(), cam_from_world.translation
    return np.vstack([camera_center(cam_from_world), (rays - t) @ R])  # x_w = R^T (x_c - t)


def _frusta_segments(images, basis: np.ndarray, depth: float) -> np.ndarray:
    """`[M x 2 x 2]` segments: each camera's frustum (`FRUSTUM_EDGES`), projected onto the map plane."""
    segs = []
    for im, cam in images:
        p = frustum_corners(cam, im.cam_from_world(), depth) @ basis[:2].T
        segs.extend([p[a], p[b]] for a, b in FRUSTUM_EDGES)
    return np.array(segs).reshape(-1, 2, 2)


def plot_map_topdown(reconstruction: pycolmap.Reconstruction, path: str | Path, up: np.ndarray | None = None,
                     frustum_depth: float | None = None, title: str | None = None) -> Path:
    """A COLMAP model seen from above: points (in their colours) and camera frusta (black).
    `up`: the world's up axis `[3]`, else chosen by `topdown_axes`. `frustum_depth`: drawn
    frustum length in map units (default 4 % of the camera spread)."""
    images, xyz, rgb = _model_arrays(reconstruction)
    if not images and not len(xyz):
        raise FuseLocError("plot_map_topdown: the reconstruction has no posed images and no points")
    poses = [im.cam_from_world() for im, _ in images]
    basis = topdown_axes(poses, up, points=xyz)
    xyz_s, rgb_s = _subsample(xyz, rgb, MAX_PLOT_POINTS)
    pts = xyz_s @ basis[:2].T
    centres = (np.array([camera_center(p) for p in poses]).reshape(-1, 3)) @ basis[:2].T
    fig = Figure(figsize=(9, 8), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], s=1.0, c=rgb_s, linewidths=0, rasterized=True, label=f"{len(xyz)} points")
    if images:
        extent = np.ptp(np.vstack([centres, np.percentile(pts, [1, 99], axis=0) if len(pts) else centres]), axis=0).max()
        depth = frustum_depth or 0.04 * max(extent, 1e-6)
        ax.add_collection(LineCollection(_frusta_segments(images, basis, depth), colors="k", linewidths=0.7))
        ax.plot(centres[:, 0], centres[:, 1], "k.", ms=3, label=f"{len(images)} cameras")
    _robust_limits(ax, pts, centres)
    ax.set_xlabel("map x (main camera spread) [m]")
    ax.set_ylabel("map y [m]")
    ax.legend(loc="best", fontsize=8, markerscale=4)
    ax.set_title(title or f"Map seen from above: {len(xyz)} points, {len(images)} cameras\n"
                          f"(up = [{basis[2, 0]:.2f}, {basis[2, 1]:.2f}, {basis[2, 2]:.2f}])", fontsize=10)
    return _save(fig, path)


# ---------------------------------------------------------------------------------- queries from above

#: Position errors' colours: small errors green, large red, on a fixed log scale so that the
#: maps of two runs (local-only and FuseLoc, say) use the same colour for the same error.
ERROR_CMAP = "RdYlGn_r"
ERROR_RANGE_M = (0.01, 100.0)
REJECTED_COLOR = "#7b3294"  # purple: refused by verification
NO_POSE_COLOR = "k"
_OUTLINE = [patheffects.withStroke(linewidth=2.6, foreground="0.15")]  # pale colours stay visible


def error_norm() -> LogNorm:
    """The position-error colour scale (metres, `ERROR_RANGE_M`, values outside clipped to its ends)."""
    return LogNorm(*ERROR_RANGE_M, clip=True)


def scene_frame(points: np.ndarray, must_show: np.ndarray, pad: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """(lo `[D]`, hi `[D]`): the scene's frame (D = 2 from above, 3 in 3D). It covers every row
    of `must_show` `[M x D]` (cameras, true query positions; NaN rows ignored) and the bulk
    (5-95 %) of the map `points` `[N x D]` as far as the cameras' extent beyond them (stray
    points far out do not shrink the scene to a dot), padded. Estimates never widen it: a pose
    500 m off would. No side is under a quarter of the longest (a street seen from above)."""
    shown = must_show[np.isfinite(must_show).all(axis=1)]
    if not len(shown) and not len(points):
        raise FuseLocError("scene_frame: nothing to frame (no points, cameras or queries)")
    bulk = np.percentile(points, [5, 95], axis=0) if len(points) else None
    lo, hi = (shown.min(0), shown.max(0)) if len(shown) else bulk
    if bulk is not None and len(shown):
        reach = float(np.max(hi - lo)) if np.max(hi - lo) > 0 else np.inf
        lo, hi = np.minimum(lo, np.maximum(bulk[0], lo - reach)), np.maximum(hi, np.minimum(bulk[1], hi + reach))
    size = max(float(np.max(hi - lo)), 1e-3)
    grow = np.maximum(0.25 * size - (hi - lo), 0) / 2
    return lo - grow - pad * size, hi + grow + pad * size


def clip_to_frame(start: np.ndarray, end: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segments from `start` `[N x 2]` (inside the frame) to `end` `[N x 2]`, cut where they
    leave the frame [lo, hi]: (new ends `[N x 2]`, clipped `[N]` bool)."""
    d = end - start
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - start) / d, np.where(d < 0, (lo - start) / d, np.inf)).min(axis=1)
    t = np.clip(t, 0.0, None)
    return start + np.minimum(t, 1.0)[:, None] * d, t < 1.0


def _map_figure(lo: np.ndarray, hi: np.ndarray, panels: int) -> tuple[Figure, list]:
    """A figure of `panels` axes side by side, each showing exactly the frame [lo, hi] in square
    metres."""
    dx, dy = hi - lo
    width = 8.0 if panels == 1 else 5.5
    axes_h = float(np.clip(width * dy / dx, 3.0, 10.0))
    fig = Figure(figsize=(width * panels + 2.0, axes_h + 2.6), dpi=100, layout="constrained")
    axes = list(np.atleast_1d(fig.subplots(1, panels, sharex=True, sharey=True)))
    for ax in axes:
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("map x [m]")
    axes[0].set_ylabel("map y [m]")
    return fig, axes


def _draw_context(ax, images, points_xy: np.ndarray, basis: np.ndarray, size: float) -> dict:
    """Map points and database camera frusta in grey; returns their legend handles by label."""
    handles = {}
    if len(points_xy):
        ax.scatter(points_xy[:, 0], points_xy[:, 1], s=1.5, c=MAP_COLOR, linewidths=0, rasterized=True, zorder=1)
        handles["map points"] = Line2D([], [], ls="", marker=".", color=MAP_COLOR)
    if images:
        segs = _frusta_segments(images, basis, 0.025 * size)
        ax.add_collection(LineCollection(segs, colors=MAP_COLOR, linewidths=0.6, zorder=1))
        handles[f"database cameras ({len(images)}; frusta seen from above)"] = Line2D(
            [], [], color=MAP_COLOR, lw=0.8, marker=">", ms=6, mfc="none")
    return handles


def _draw_estimates(ax, outcomes: QueryOutcomes, true_xy: np.ndarray, est_xy: np.ndarray, lo, hi) -> dict:
    """Arrows from truth to estimate, coloured by position error, and the estimates' markers
    (a dot when right, an X when wrong); an arrow to an estimate outside the frame ends at the
    frame's edge with the error written there. Returns the legend handles by label."""
    cmap, norm = colormaps[ERROR_CMAP], error_norm()
    idx = np.flatnonzero(outcomes.mask(RIGHT, WRONG))
    ends, clipped = clip_to_frame(true_xy[idx], est_xy[idx], lo, hi)
    min_arrow = 0.01 * float(np.max(hi - lo))  # shorter ones: the marker alone
    drawn = np.linalg.norm(ends - true_xy[idx], axis=1) >= min_arrow
    for i, start, end, cut, arrow in zip(idx, true_xy[idx], ends, clipped, drawn):
        err = outcomes.translation_errors_m[i]
        if arrow:
            ax.annotate("", xy=end, xytext=start, zorder=3,
                        arrowprops={"arrowstyle": "-|>", "color": cmap(norm(err)), "lw": 1.3, "shrinkA": 0,
                                    "shrinkB": 0, "mutation_scale": 11, "path_effects": _OUTLINE})
        if cut:
            ax.annotate(f"{err:.0f} m", xy=end, xytext=(0, 0), textcoords="offset points", fontsize=7, zorder=5,
                        ha="right" if end[0] >= hi[0] - 1e-9 else "left",
                        va="top" if end[1] >= hi[1] - 1e-9 else "bottom",
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "0.5", "lw": 0.5, "alpha": 0.85})
    handles = {}
    if drawn.any():
        handles["arrow: from the true position to the estimate"] = Line2D([], [], color="0.3", lw=1.3, marker=">",
                                                                          ms=5)
    within = threshold_label(*PRECISION_THRESHOLD)
    for kind, marker, size, label in ((RIGHT, "o", 26, f"estimate, right: within {within}"),
                                      (WRONG, "X", 70, f"estimate, wrong: beyond {within}")):
        sel = idx[np.array([outcomes.kinds[i] == kind for i in idx], dtype=bool) & ~clipped]
        if len(sel):
            ax.scatter(est_xy[sel, 0], est_xy[sel, 1], c=outcomes.translation_errors_m[sel], cmap=cmap, norm=norm,
                       marker=marker, s=size, edgecolors="k", linewidths=0.6, zorder=4)
        if outcomes.count(kind):
            typical = np.median(outcomes.translation_errors_m[outcomes.mask(kind)])
            handles[label] = Line2D([], [], ls="", marker=marker, ms=7 if kind == RIGHT else 9, mec="k",
                                    mfc=cmap(norm(typical)))
    if clipped.any():
        handles["estimate outside the frame: the arrow ends at the edge, its error written there"] = Line2D(
            [], [], color="0.3", lw=1.3, marker="$|$", ms=9)
    return handles


def _draw_failures(ax, outcomes: QueryOutcomes, true_xy: np.ndarray, refused_xy: np.ndarray, lo, hi) -> dict:
    """Queries without a returned pose, at their true positions: refused by verification (a
    purple square, dashed to where the refused pose was) or no pose at all (a black cross).
    Returns the legend handles by label."""
    handles = {}
    rej = np.flatnonzero(outcomes.mask(REJECTED))
    if len(rej):
        ends, _ = clip_to_frame(true_xy[rej], refused_xy[rej], lo, hi)
        segs = np.stack([true_xy[rej], ends], axis=1)
        ax.add_collection(LineCollection(segs, colors=REJECTED_COLOR, linewidths=0.9, linestyles="--", zorder=2))
        ax.scatter(true_xy[rej, 0], true_xy[rej, 1], marker="s", s=70, facecolors="none",
                   edgecolors=REJECTED_COLOR, linewidths=1.5, zorder=4)
        handles["refused by verification: dashed to the refused pose"] = Line2D(
            [], [], color=REJECTED_COLOR, ls="--", lw=0.9, marker="s", ms=8, mfc="none", mew=1.5)
    none = np.flatnonzero(outcomes.mask(NO_POSE))
    if len(none):
        ax.scatter(true_xy[none, 0], true_xy[none, 1], marker="x", s=50, c=NO_POSE_COLOR, linewidths=1.6, zorder=4)
        handles["no pose returned"] = Line2D([], [], ls="", marker="x", ms=8, mew=1.6, color=NO_POSE_COLOR)
    return handles


def _error_colorbar(fig, axes) -> None:
    cb = fig.colorbar(ScalarMappable(error_norm(), colormaps[ERROR_CMAP]), ax=axes, shrink=0.8, extend="both")
    cb.set_label("position error of the estimate (camera centre distance) [m]")
    for t in sorted({t for t, _ in DEFAULT_THRESHOLDS}):
        cb.ax.axhline(t, color="k", lw=0.8, ls="--")


def outcome_counts(outcomes: QueryOutcomes) -> str:
    """'5 localized / 2 right / 8 queries (3 wrong, 1 refused by verification, 2 no pose)': the
    counts a query map's panel title gives."""
    n_right, n_wrong = outcomes.count(RIGHT), outcomes.count(WRONG)
    parts = [f"{n_wrong} wrong"] if n_wrong else []
    parts += [f"{outcomes.count(REJECTED)} refused by verification"] if outcomes.count(REJECTED) else []
    parts += [f"{outcomes.count(NO_POSE)} no pose"] if outcomes.count(NO_POSE) else []
    return (f"{n_right + n_wrong} localized / {n_right} right / {outcomes.num_queries} queries"
            + (f" ({', '.join(parts)})" if parts else ""))


def query_map_figure(panels: Mapping[str, QueryOutcomes] | QueryOutcomes, model: pycolmap.Reconstruction | None = None,
                     up: np.ndarray | None = None, title: str | None = None) -> Figure:
    """Estimated against true query camera positions, seen from above, one panel per method
    (`{label: QueryOutcomes}` from `pipeline.query_outcomes.query_outcomes`, or one QueryOutcomes):
    an arrow from each true position (open circle) to its estimate, coloured by the position
    error (`ERROR_RANGE_M`, log scale, one colour bar in metres); right estimates as dots, wrong
    ones (beyond PRECISION_THRESHOLD) as X, queries refused by verification or without a pose
    marked at their true positions; each panel's title counts them (`outcome_counts`). With
    `model`, its points and database camera frusta in grey, and the up axis from its cameras
    (`up` `[3]` overrides). All panels share the scene's frame (`scene_frame`), never widened
    by a far estimate. `plot_query_map` saves it."""
    if isinstance(panels, QueryOutcomes):
        panels = {"": panels}
    if not panels or any(not o.num_queries or not o.has_ground_truth for o in panels.values()):
        raise FuseLocError("plot_query_map: needs queries with ground-truth poses")
    first = next(iter(panels.values()))
    images, xyz, _ = _model_arrays(model) if model is not None else ([], np.zeros((0, 3)), None)
    db_poses = [im.cam_from_world() for im, _ in images]
    basis = topdown_axes(db_poses or list(first.true_poses), up, points=xyz if len(xyz) else None)
    plane = basis[:2].T
    pts = _subsample(xyz, None, MAX_PLOT_POINTS)[0] @ plane
    db = np.array([camera_center(p) for p in db_poses]).reshape(-1, 3) @ plane
    lo, hi = scene_frame(pts, np.vstack([db, *(o.true_centres @ plane for o in panels.values())]))

    fig, axes = _map_figure(lo, hi, len(panels))
    handles: dict = {}
    for ax, (label, o) in zip(axes, panels.items()):
        true_xy, est_xy, refused_xy = (c @ plane for c in (o.true_centres, o.estimated_centres, o.refused_centres))
        handles |= _draw_context(ax, images, pts, basis, float(np.max(hi - lo)))
        ax.scatter(true_xy[:, 0], true_xy[:, 1], marker="o", s=30, facecolors="none", edgecolors="k",
                   linewidths=0.9, zorder=3)
        handles["true position (ground truth)"] = Line2D([], [], ls="", marker="o", ms=6, mfc="none", mec="k")
        handles |= _draw_estimates(ax, o, true_xy, est_xy, lo, hi)
        handles |= _draw_failures(ax, o, true_xy, refused_xy, lo, hi)
        ax.set_title((f"{label}\n" if label else "") + outcome_counts(o), fontsize=9)
    _error_colorbar(fig, axes)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle(title or "Query cameras seen from above: arrows run from each true position to its estimate, "
                          f"coloured by the position error; right: within {threshold_label(*PRECISION_THRESHOLD)}",
                 fontsize=10)
    return fig


def plot_query_map(outcomes: Mapping[str, QueryOutcomes] | QueryOutcomes, path: str | Path,
                   model: pycolmap.Reconstruction | None = None, up: np.ndarray | None = None,
                   title: str | None = None) -> Path:
    """`query_map_figure` (estimated against true query positions from above; one panel per
    method when given `{label: QueryOutcomes}`) as a PNG."""
    return _save(query_map_figure(outcomes, model, up, title), path)


# ---------------------------------------------------------------------------------- images

def plot_keypoints(image, keypoints: np.ndarray, path: str | Path, scores: np.ndarray | None = None,
                   title: str | None = None) -> Path:
    """An image (path or `[H x W x 3]` array) with its keypoints `[N x 2]` (COLMAP pixel
    coordinates), coloured by `scores` `[N]` when given."""
    image = _as_image(image)
    kp = check_shape("keypoints", np.asarray(keypoints, dtype=np.float64), (None, 2))
    fig, ax = _image_axes(image)
    s = _marker_size(image.shape[1]) / 2
    if scores is not None:
        scores = check_shape("scores", np.asarray(scores, dtype=np.float64), (len(kp),))
        sc = ax.scatter(kp[:, 0], kp[:, 1], s=s, c=scores, cmap="plasma", linewidths=0)
        fig.colorbar(sc, ax=ax, shrink=0.6).set_label("score")
    else:
        ax.scatter(kp[:, 0], kp[:, 1], s=s, c="#ffdd00", edgecolors="k", linewidths=0.2)
    ax.set_title(title or f"{len(kp)} keypoints ({image.shape[1]} x {image.shape[0]} px)", fontsize=10)
    return _save(fig, path)


def in_frustum(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, points3D: np.ndarray,
               max_depth: float | None = None) -> np.ndarray:
    """`[N]` bool: is each world point `[N x 3]` inside the camera's viewing frustum: in front
    of it, projecting inside the image (0 <= u <= width, 0 <= v <= height), and no deeper than
    `max_depth` when given? With lens distortion, points far outside the field of view can fold
    back into the image; they are caught by checking that the projected pixel maps back to the
    point's ray."""
    points3D = check_shape("points3D", np.asarray(points3D, dtype=np.float64), (None, 3))
    pix, depth = project(camera, cam_from_world, points3D)
    with np.errstate(invalid="ignore"):
        inside = (depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] <= camera.width) & (pix[:, 1] >= 0) & (pix[:, 1] <= camera.height)
    if max_depth is not None:
        inside &= depth <= max_depth
    if inside.any() and not camera.is_undistorted():
        idx = np.flatnonzero(inside)
        ray = to_camera(cam_from_world, points3D[idx])
        ray = ray[:, :2] / ray[:, 2:]
        back = camera.cam_from_img(pix[idx])
        folded = np.linalg.norm(back - ray, axis=1) > 1e-3 * (1 + np.linalg.norm(ray, axis=1))
        inside[idx[folded]] = False
    return inside


def _to_border(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, points3D: np.ndarray) -> np.ndarray:
    """Pixels `[N x 2]` on the image border in the direction of each (in-front) point, from the
    principal point, using the pinhole part of the camera (distortion is meaningless out there)."""
    pc = to_camera(cam_from_world, points3D)
    c = np.array([camera.principal_point_x, camera.principal_point_y])
    f = np.array([camera.focal_length_x, camera.focal_length_y])
    d = f * pc[:, :2] / pc[:, 2:]  # offset from the principal point
    lo, hi = -c, np.array([camera.width, camera.height]) - c
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf)).min(axis=1)
    s = np.clip(s, 0, 1)[:, None]
    margin = 0.005 * max(camera.width, camera.height)  # keep markers visible on the edge
    return np.clip(c + s * d, margin, np.array([camera.width, camera.height]) - margin)


def plot_matched_points(image, camera: pycolmap.Camera, cam_from_world_gt: pycolmap.Rigid3d,
                        points3D: np.ndarray, path: str | Path, max_depth: float | None = None,
                        keypoints: np.ndarray | None = None, title: str | None = None) -> Path:
    """The paper's Figure 2: the map points `[N x 3]` matched to one query, green when inside
    the query's ground-truth frustum (`in_frustum`), red when not, with the percentage inside
    in the top-right corner.

    With `keypoints` `[N x 2]` (the query keypoint each point was matched from) every match is
    drawn at its keypoint, as in the paper. Without, green points are drawn where they project
    and red ones in front of the camera on the image border in their direction; red ones behind
    the camera cannot be placed and are counted in the title. `image` may be None (a blank
    canvas of the camera's size)."""
    points3D = check_shape("points3D", np.asarray(points3D, dtype=np.float64), (None, 3))
    if image is None:
        image = np.full((camera.height, camera.width, 3), 235, np.uint8)
    image = _as_image(image)
    if image.shape[:2] != (camera.height, camera.width):
        raise ShapeError(f"image is {image.shape[1]} x {image.shape[0]} px but the camera is "
                         f"{camera.width} x {camera.height}")
    inside = in_frustum(camera, cam_from_world_gt, points3D, max_depth)
    fig, ax = _image_axes(image)
    s = _marker_size(camera.width)
    n_behind = 0
    if keypoints is not None:
        kp = check_shape("keypoints", np.asarray(keypoints, dtype=np.float64), (len(points3D), 2))
        xy_in, xy_out = kp[inside], kp[~inside]
    else:
        pix, depth = project(camera, cam_from_world_gt, points3D)
        xy_in = pix[inside]
        front_out = ~inside & (depth > 0)
        xy_out = _to_border(camera, cam_from_world_gt, points3D[front_out])
        n_behind = int(np.count_nonzero(depth <= 0))
    ax.scatter(xy_out[:, 0], xy_out[:, 1], s=s, c=OUTSIDE_COLOR, edgecolors="k", linewidths=0.3,
               label=f"outside the frustum ({len(points3D) - int(inside.sum())})")
    ax.scatter(xy_in[:, 0], xy_in[:, 1], s=s, c=INSIDE_COLOR, edgecolors="k", linewidths=0.3,
               label=f"inside the frustum ({int(inside.sum())})")
    pct = 100.0 * inside.mean() if len(inside) else 0.0
    ax.text(0.98, 0.97, f"{pct:.1f}%", transform=ax.transAxes, ha="right", va="top", fontsize=16,
            color="white", bbox=dict(facecolor="black", alpha=0.6, edgecolor="none"))
    ax.legend(loc="lower left", fontsize=8)
    where = "" if keypoints is not None else (
        "; red in front of the camera drawn on the border" + (f", {n_behind} behind it not drawn" if n_behind else ""))
    depth_note = f", depth <= {max_depth:g}" if max_depth is not None else ""
    ax.set_title(title or f"{int(inside.sum())}/{len(points3D)} matched points inside the ground-truth frustum"
                          f"{depth_note}{where}", fontsize=10)
    return _save(fig, path)
