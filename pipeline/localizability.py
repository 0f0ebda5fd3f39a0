"""Can a query be localized from a map at all? The structure it sees, checked against its depth.

A structure-based localizer needs 2D-3D matches, so a query whose true view contains (almost) no
map point cannot be localized by any method: real benchmarks avoid such queries because their
ground truth comes from registering the query against the same structure. On rendered scenes we
know every query's depth, so the test is direct: project the map's 3D points into the query with
its true pose and keep those in front of the camera, inside the image and at the depth the
renderer saw at that pixel (not hidden behind a closer wall). A query is localizable with at
least `MIN_POINTS` such points.

    mask  = depth_consistent(xyz, R, t, params, depth)            # [N] bool
    count = visible_point_counts(xyz, poses, params, depth_of)     # {name: int}
"""
from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

from ..core.errors import FuseLocError

#: depth-consistent map points a query's true view must hold to count as localizable
MIN_POINTS = 50
#: |z - d| / d allowed between a point's camera depth z and the rendered depth d at its pixel.
#: The triangulated city map agrees with the renderer to 0.24 % at the median, 85 % of its
#: observations within 2 % (docs/benchmark.md, "Triangulated city map vs the renderer").
DEPTH_TOLERANCE = 0.02


def depth_consistent(xyz: np.ndarray, R: np.ndarray, t: np.ndarray, params: Sequence[float], depth: np.ndarray,
                     tolerance: float = DEPTH_TOLERANCE, max_range: float | None = None) -> np.ndarray:
    """Which of the world points `xyz` `[N x 3]` a PINHOLE camera (cam_from_world `R` `[3 x 3]`,
    `t` `[3]`, `params` fx, fy, cx, cy) sees at the depth of its z-depth map `depth` `[H x W]`
    (0: nothing hit). Pixel (col, row) = floor of the projection (COLMAP: pixel centres at +0.5).
    `max_range`: points farther than this z-depth do not count. Returns `[N]` bool."""
    fx, fy, cx, cy = (float(v) for v in params)
    pc = np.asarray(xyz, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    z = pc[:, 2]
    h, w = depth.shape
    out = np.zeros(len(pc), bool)
    front = z > 1e-6
    if max_range is not None:
        front &= z <= max_range
    if not front.any():
        return out
    idx = np.flatnonzero(front)
    u = np.floor(fx * pc[idx, 0] / z[idx] + cx)
    v = np.floor(fy * pc[idx, 1] / z[idx] + cy)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx, u, v = idx[inside], u[inside].astype(np.int64), v[inside].astype(np.int64)
    d = depth[v, u].astype(np.float64)
    ok = (d > 0) & (np.abs(z[idx] - d) <= tolerance * np.maximum(d, 1e-9))
    out[idx[ok]] = True
    return out


def visible_point_counts(xyz: np.ndarray, poses: Mapping[str, object], params: Sequence[float],
                         depth_of: Callable[[str], np.ndarray], tolerance: float = DEPTH_TOLERANCE) -> dict[str, int]:
    """Depth-consistent points of `xyz` `[N x 3]` per pose: `poses` maps a name to a
    pycolmap.Rigid3d cam_from_world (or an (R, t) pair), `depth_of(name)` gives its `[H x W]`
    depth map; all cameras share the PINHOLE `params`."""
    counts = {}
    for name, pose in poses.items():
        R, t = (pose.rotation.matrix(), pose.translation) if hasattr(pose, "rotation") else pose
        counts[name] = int(depth_consistent(xyz, R, t, params, depth_of(name), tolerance).sum())
    return counts


def map_points(model) -> np.ndarray:
    """The 3D points `[N x 3]` of a pycolmap.Reconstruction (the map a localizer matches against)."""
    pts = [p.xyz for p in model.points3D.values()]
    return np.array(pts, np.float64).reshape(-1, 3)


def scene_query_localizability(scene_dir, model, tolerance: float = DEPTH_TOLERANCE) -> dict[str, int]:
    """Per query pose of a rendered scene (`scene_dir` from `make_scene`; the conditions of a pose
    share its depth, so one entry per pose, keyed by its file name `q0000.png`): the number of
    `model`'s points it sees, depth-consistent. `localizable_share` turns it into the share."""
    from pathlib import Path

    from ..storage.poses import read_poses
    from ..storage.queries import read_query_list
    from .scene import read_depth

    scene_dir = Path(scene_dir)
    gt = read_poses(scene_dir / "queries_gt.txt")
    cameras = {q.name: q.camera for q in read_query_list(scene_dir / "queries.txt")}
    poses, names, params = {}, {}, None
    for name, pose in sorted(gt.items()):
        stem = Path(name).name
        if stem in poses:
            continue
        cam = cameras[name]
        if cam.model.name != "PINHOLE":
            raise FuseLocError(f"localizability needs PINHOLE query cameras, {name} has {cam.model.name}")
        poses[stem], names[stem], params = pose, name, params or list(cam.params)
    return visible_point_counts(map_points(model), poses, params, lambda stem: read_depth(scene_dir, names[stem]),
                                tolerance)


def localizable_share(counts: Mapping[str, int], min_points: int = MIN_POINTS) -> float:
    """Share of the poses in `counts` (from `visible_point_counts`) with at least `min_points`."""
    return float(np.mean([c >= min_points for c in counts.values()])) if counts else float("nan")
