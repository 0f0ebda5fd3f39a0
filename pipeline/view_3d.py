"""An interactive 3D view of a map and its localized queries, as one self-contained HTML file
(plotly, its JavaScript embedded: it opens offline, from a mail attachment or a CI artifact).

    path = write_view_3d("view.html", model=rec, outcomes=query_outcomes(gt, estimates, records))

Drawn: the map points (a seeded subsample, in their own colours), the database cameras as grey
frusta, the true query cameras (black), the estimated ones coloured by their position error (the
top-down map's colours, `pipeline.viz.ERROR_CMAP` on `ERROR_RANGE_M`) with a line from truth to
estimate, poses refused by verification (purple, dashed) and queries with no pose (black
crosses). Hovering a camera shows its image name, its errors and its verification score. The
view is framed on the scene (`pipeline.viz.scene_frame`, in 3D): an estimate far outside it is
cut at the box, as in the top-down map. Query frusta borrow the shape (field of view) of
the model's first camera, since pose files carry no intrinsics.

Every trace carries `meta = {"role": ROLE}` (ROLES), and the query traces name their queries in
`customdata`, so a test or a script can find them in the HTML's embedded figure.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import FuseLocError, MissingDependencyError
from ..core.geometry import camera_center
from ..storage.atomic import write_text_atomic
from .evaluation import format_pose_error
from .query_outcomes import NO_POSE, REJECTED, RIGHT, WRONG, QueryOutcomes, refused_errors
from .viz import ERROR_CMAP, ERROR_RANGE_M, _model_arrays, _subsample, frustum_corners, scene_frame, topdown_axes

logger = logging.getLogger(__name__)

#: Map points drawn at most (a seeded random subset beyond that): a browser turns 50k points
#: smoothly and the HTML stays under ~8 MB with plotly's 4.6 MB of JavaScript.
MAX_VIEW_POINTS = 50_000
#: Trace roles (`meta["role"]`), in drawing order.
ROLES = ("points", "database", "true", "estimated", "estimate-centres", "error-lines", "refused", "no-pose")
#: Vertex order drawing all 8 edges of a frustum (`frustum_corners` rows; None: pen up) in two strokes.
_FRUSTUM_PATH = (1, 2, 3, 4, 1, 0, 2, None, 3, 0, 4, None)
_DEFAULT_CAMERA = pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[500.0, 320.0, 240.0])


def require_plotly():
    """plotly.graph_objects, or MissingDependencyError naming the extra that installs it."""
    try:
        import plotly.graph_objects as go
    except ModuleNotFoundError as e:
        raise MissingDependencyError("the 3D view needs plotly, which is not installed; install FuseLoc's 'viz' "
                                     "extra: pip install 'fuseloc[viz]'") from e
    return go


def _frusta_path(cameras, poses, depth: float, texts) -> tuple[np.ndarray, list[str]]:
    """(vertices `[12 M x 3]` with NaN rows between strokes, one hover text per vertex) for the
    frusta of M (camera, cam_from_world) pairs."""
    verts, hover = [], []
    for camera, pose, text in zip(cameras, poses, texts):
        c = frustum_corners(camera, pose, depth)
        verts.extend(np.full(3, np.nan) if k is None else c[k] for k in _FRUSTUM_PATH)
        hover.extend([text] * len(_FRUSTUM_PATH))
    return np.array(verts, dtype=np.float64).reshape(-1, 3), hover


def _xyz(a: np.ndarray) -> dict:
    a = np.asarray(a, dtype=np.float32).reshape(-1, 3)  # float32: half the bytes, sub-mm at city scale
    return {"x": a[:, 0], "y": a[:, 1], "z": a[:, 2]}


def _log_error(err: np.ndarray) -> np.ndarray:
    """log10 of position errors [m], clipped to ERROR_RANGE_M (the colour axis)."""
    lo, hi = ERROR_RANGE_M
    return np.log10(np.clip(np.nan_to_num(err, nan=hi, posinf=hi), lo, hi))


def _error_colorbar() -> dict:
    lo, hi = (round(math.log10(v)) for v in ERROR_RANGE_M)
    labels = {-2: "1 cm", -1: "10 cm", 0: "1 m", 1: "10 m", 2: "100 m", 3: "1 km"}
    ticks = list(range(lo, hi + 1))
    return {"title": {"text": "position error [m]"}, "tickvals": ticks,
            "ticktext": [labels.get(t, f"1e{t} m") for t in ticks], "len": 0.6}


def _hover(outcomes: QueryOutcomes, i: int, refused: np.ndarray) -> str:
    lines = [f"<b>{outcomes.names[i]}</b>", outcomes.kinds[i]]
    t, r = outcomes.translation_errors_m[i], outcomes.rotation_errors_deg[i]
    if np.isfinite(t):
        lines.append("error " + format_pose_error(float(t), float(r)))
    elif np.isfinite(refused[i, 0]):
        lines.append("refused pose's error " + format_pose_error(float(refused[i, 0]), float(refused[i, 1])))
    if np.isfinite(outcomes.scores[i]):
        lines.append(f"verification score {outcomes.scores[i]:.2f}")
    if outcomes.reasons[i]:
        lines.append(outcomes.reasons[i][:120])
    return "<br>".join(lines)


def _eye(basis: np.ndarray, views: np.ndarray) -> np.ndarray:
    """Where the 3D view looks from (plotly's eye, from the box centre): above the map, across
    the cameras' main spread (`basis` rows: spread, across, up), on the side they look away
    from (mean viewing direction of `views` `[M x 3]`): behind an arc of cameras facing a
    facade, beside a street rather than along it, which would foreshorten it."""
    v = views.mean(0) if len(views) else -basis[1]
    side = basis[1] if np.dot(v, basis[1]) <= 0 else -basis[1]
    eye = side + 0.9 * basis[2]  # box units scale all axes alike (aspectratio follows the box): a direction stays one
    return 1.15 * eye / np.linalg.norm(eye)


def _scene_layout(lo: np.ndarray, hi: np.ndarray, basis: np.ndarray, views: np.ndarray) -> dict:
    """Axes fixed to the box (equal scale), the map's up axis up, seen from `_eye`."""
    size = hi - lo
    axis = {"showbackground": False, "showgrid": False, "zeroline": False, "showticklabels": False, "title": ""}
    return {
        "xaxis": {**axis, "range": [lo[0], hi[0]]}, "yaxis": {**axis, "range": [lo[1], hi[1]]},
        "zaxis": {**axis, "range": [lo[2], hi[2]]},
        "aspectmode": "manual", "aspectratio": dict(zip("xyz", (size / size.max()).tolist())),
        "camera": {"up": dict(zip("xyz", basis[2].tolist())),
                   "eye": dict(zip("xyz", _eye(basis, views).tolist()))},
    }


def _map_traces(go, model, max_points: int, seed: int, depth: float) -> list:
    images, xyz, rgb = _model_arrays(model)
    traces = []
    if len(xyz):
        shown, colours = _subsample(xyz, rgb, max_points, seed)
        rgb8 = np.round(255 * colours).astype(int)
        traces.append(go.Scatter3d(
            **_xyz(shown), mode="markers", name=f"map points ({len(shown)} of {len(xyz)})", hoverinfo="skip",
            marker={"size": 1.5, "color": [f"rgb({r},{g},{b})" for r, g, b in rgb8]}, meta={"role": "points"}))
    if images:
        verts, hover = _frusta_path([c for _, c in images], [im.cam_from_world() for im, _ in images], depth,
                                    [im.name for im, _ in images])
        traces.append(go.Scatter3d(**_xyz(verts), mode="lines", name=f"database cameras ({len(images)})",
                                   line={"color": "rgb(150,150,150)", "width": 1.5}, hovertext=hover,
                                   hoverinfo="text", meta={"role": "database"}))
    return traces


def _query_traces(go, outcomes: QueryOutcomes, camera: pycolmap.Camera, depth: float) -> list:
    refused = refused_errors(outcomes)
    hover = [_hover(outcomes, i, refused) for i in range(outcomes.num_queries)]
    names = np.array(outcomes.names, dtype=object)
    traces = []
    true = [i for i, p in enumerate(outcomes.true_poses) if p is not None]
    if true:
        verts, text = _frusta_path([camera] * len(true), [outcomes.true_poses[i] for i in true], depth,
                                   [hover[i] for i in true])
        traces.append(go.Scatter3d(**_xyz(verts), mode="lines", name=f"true query cameras ({len(true)})",
                                   line={"color": "black", "width": 2}, hovertext=text, hoverinfo="text",
                                   customdata=np.repeat(names[true], len(_FRUSTUM_PATH)), meta={"role": "true"}))
    est = [i for i, p in enumerate(outcomes.estimated_poses) if p is not None]
    if est:
        traces += _estimate_traces(go, outcomes, est, camera, depth, hover, names)
    rejected = np.flatnonzero(outcomes.mask(REJECTED))
    if len(rejected):
        verts, text = _frusta_path([camera] * len(rejected), [outcomes.refused_poses[i] for i in rejected], depth,
                                   [hover[i] for i in rejected])
        traces.append(go.Scatter3d(**_xyz(verts), mode="lines", name=f"refused by verification ({len(rejected)})",
                                   line={"color": "#7b3294", "width": 2, "dash": "dash"}, hovertext=text,
                                   hoverinfo="text", customdata=np.repeat(names[rejected], len(_FRUSTUM_PATH)),
                                   meta={"role": "refused"}))
    none = [i for i in np.flatnonzero(outcomes.mask(NO_POSE)) if outcomes.true_poses[i] is not None]
    if none:
        traces.append(go.Scatter3d(**_xyz(outcomes.true_centres[none]), mode="markers",
                                   name=f"no pose returned ({len(none)})", hovertext=[hover[i] for i in none],
                                   hoverinfo="text", marker={"symbol": "x", "size": 6, "color": "black"},
                                   customdata=names[none], meta={"role": "no-pose"}))
    return traces


def _estimate_traces(go, outcomes: QueryOutcomes, est: list[int], camera, depth: float, hover, names) -> list:
    """Estimated frusta and centres (coloured by position error when there is ground truth) and
    the lines from truth to estimate."""
    scored = outcomes.has_ground_truth
    colour = _log_error(outcomes.translation_errors_m[est])
    lo, hi = (math.log10(v) for v in ERROR_RANGE_M)
    verts, text = _frusta_path([camera] * len(est), [outcomes.estimated_poses[i] for i in est], depth,
                               [hover[i] for i in est])
    line = ({"color": np.repeat(colour, len(_FRUSTUM_PATH)), "colorscale": ERROR_CMAP, "cmin": lo, "cmax": hi,
             "width": 3} if scored else {"color": "rgb(31,119,180)", "width": 3})
    marker = ({"size": 4, "color": colour, "colorscale": ERROR_CMAP, "cmin": lo, "cmax": hi,
               "colorbar": _error_colorbar(), "line": {"color": "black", "width": 1}} if scored
              else {"size": 4, "color": "rgb(31,119,180)"})
    wrong = sum(outcomes.kinds[i] == WRONG for i in est)
    label = (f"estimated query cameras ({len(est)}: {sum(outcomes.kinds[i] == RIGHT for i in est)} right, "
             f"{wrong} wrong)" if scored else f"estimated query cameras ({len(est)})")
    traces = [
        go.Scatter3d(**_xyz(verts), mode="lines", name=label, line=line, hovertext=text, hoverinfo="text",
                     customdata=np.repeat(names[est], len(_FRUSTUM_PATH)), legendgroup="estimated",
                     meta={"role": "estimated"}),
        go.Scatter3d(**_xyz(outcomes.estimated_centres[est]), mode="markers", name="estimated camera centres",
                     marker=marker, hovertext=[hover[i] for i in est], hoverinfo="text", customdata=names[est],
                     legendgroup="estimated", showlegend=False, meta={"role": "estimate-centres"}),
    ]
    if scored:
        pairs = np.stack([outcomes.true_centres[est], outcomes.estimated_centres[est],
                          np.full((len(est), 3), np.nan)], axis=1).reshape(-1, 3)
        traces.append(go.Scatter3d(**_xyz(pairs), mode="lines", name="truth to estimate (cut at the box)",
                                   line={"color": np.repeat(colour, 3), "colorscale": ERROR_CMAP, "cmin": lo,
                                         "cmax": hi, "width": 4}, hoverinfo="skip", meta={"role": "error-lines"}))
    return traces


def view_title(outcomes: QueryOutcomes | None, model: pycolmap.Reconstruction | None, label: str | None = None) -> str:
    """The view's default title: `label` (e.g. the method), the map's and the queries' counts."""
    parts = []
    if model is not None:
        parts.append(f"map: {model.num_points3D()} points, {model.num_reg_images()} database cameras")
    if outcomes is not None:
        n = outcomes.num_queries
        if outcomes.has_ground_truth:
            parts.append(f"queries: {outcomes.count(RIGHT, WRONG)} localized / {outcomes.count(RIGHT)} right / {n}")
        else:
            parts.append(f"queries: {n - outcomes.count(NO_POSE, REJECTED)} localized / {n} (no ground truth)")
    return f"{label or 'FuseLoc view'} — " + "; ".join(parts)


def write_view_3d(path: str | Path, model: pycolmap.Reconstruction | None = None,
                  outcomes: QueryOutcomes | None = None, max_points: int = MAX_VIEW_POINTS, seed: int = 0,
                  up: np.ndarray | None = None, title: str | None = None, label: str | None = None) -> Path:
    """Write the 3D view (module docstring) of `model` and/or the queries' `outcomes`
    (`pipeline.query_outcomes.query_outcomes`) to the HTML file `path`; returns it. `max_points`:
    map points drawn at most (a random subset drawn with `seed`); `up` `[3]`: the world's up
    axis (default: `pipeline.viz.topdown_axes` of the cameras); `title`: replaces `view_title`'s,
    which starts with `label`."""
    if model is None and outcomes is None:
        raise FuseLocError("write_view_3d: nothing to draw (no model, no queries)")
    go = require_plotly()
    images, xyz, _ = _model_arrays(model) if model is not None else ([], np.zeros((0, 3)), None)
    db_poses = [im.cam_from_world() for im, _ in images]
    query_poses = [] if outcomes is None else [p for p in (*outcomes.true_poses, *outcomes.estimated_poses) if p]
    basis = topdown_axes(db_poses or query_poses, up, points=xyz if len(xyz) else None)
    must_show = np.array([camera_center(p) for p in db_poses]).reshape(-1, 3)
    if outcomes is not None:
        must_show = np.vstack([must_show, outcomes.true_centres if outcomes.has_ground_truth
                               else outcomes.estimated_centres])
    lo, hi = scene_frame(_subsample(xyz, None, MAX_VIEW_POINTS)[0], must_show)
    depth = 0.03 * float(np.max(hi - lo))
    camera = images[0][1] if images else _DEFAULT_CAMERA

    fig = go.Figure(_map_traces(go, model, max_points, seed, depth) if model is not None else [])
    if outcomes is not None:
        fig.add_traces(_query_traces(go, outcomes, camera, depth))
    views = np.array([p.rotation.matrix()[2] for p in db_poses or query_poses]).reshape(-1, 3)
    fig.update_layout(title={"text": title or view_title(outcomes, model, label), "font": {"size": 14}},
                      scene=_scene_layout(lo, hi, basis, views), template="plotly_white",
                      legend={"x": 0.01, "y": 0.98, "bgcolor": "rgba(255,255,255,0.7)"},
                      margin={"l": 0, "r": 0, "t": 40, "b": 0}, hoverlabel={"align": "left"})
    html = fig.to_html(include_plotlyjs=True, full_html=True, config={"displaylogo": False, "responsive": True})
    path = write_text_atomic(Path(path), html)
    logger.info("wrote the 3D view %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return path
