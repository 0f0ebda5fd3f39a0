"""Where the database saw the city: the structure a map of the database images can hold, and
query poses that see enough of it to be localizable (the benchmark presets' queries).

A map triangulated from the database can only hold surface that at least two database images
see, near enough to match. `database_seen_points` samples that surface from the database poses'
depth (ray-cast at 1/`stride` resolution), keeps the samples another database camera sees at
the same depth within `SEEN_RANGE` m, and thins them to one per `VOXEL` m cell, so the count a
query sees measures seen surface area, not how many database images happen to look at it.
`localizable_query_poses` draws candidate poses near the database drive
(`trajectories.near_database_pose`) and keeps those whose true view holds at least
`preset.min_seen_points` of these points depth-consistent within QUERY_RANGE m
(`pipeline.localizability.depth_consistent` against the full-resolution depth the scene writes
for the query), until `preset.num_query_poses` are kept.
"""
from __future__ import annotations

import logging

import numpy as np

from ..localizability import depth_consistent
from .layout import CityLayout
from .presets import ScenePreset
from .render import Intrinsics, SceneAssets, render_geometry
from .trajectories import Pose, near_database_pose

log = logging.getLogger(__name__)

#: a database camera sees a point for mapping within this range (m): features farther away are
#: too small to match between views 10 m apart
SEEN_RANGE = 40.0
#: a query counts the seen points within this z-depth (m): a map point farther away is rarely
#: matched (calibrated on `small`, see presets.MIN_SEEN_POINTS)
QUERY_RANGE = 20.0
#: seen surface is counted once per cell of this size (m)
VOXEL = 0.25
#: a benchmark preset gives up after this many candidates per kept pose
MAX_TRIES_PER_POSE = 50


def _depth(assets: SceneAssets, intr: Intrinsics, pose: Pose, far: float) -> np.ndarray:
    """`[H x W]` float32 z-depth, 0 where nothing within `far`: exactly what make_scene writes."""
    depth = render_geometry(assets, intr, pose.R, pose.t, far)[0]
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def _unproject(intr: Intrinsics, pose: Pose, depth: np.ndarray) -> np.ndarray:
    """World points `[K x 3]` behind the pixels of `depth` `[H x W]` that hit something."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u + 0.5 - intr.cx) / intr.fx * z, (v + 0.5 - intr.cy) / intr.fy * z, z], axis=1)
    return (pc - pose.t) @ pose.R  # R^T (pc - t)


def database_seen_points(layout: CityLayout, preset: ScenePreset, db: list[Pose], stride: int = 4,
                         assets: SceneAssets | None = None) -> np.ndarray:
    """Surface points `[N x 3]` (one per VOXEL cell) that at least two database cameras see at
    their rendered depth within SEEN_RANGE m. Deterministic for a layout and database."""
    assets = assets or SceneAssets(layout)
    lo = Intrinsics.from_fov(preset.width // stride, preset.height // stride, preset.fov_deg)
    depths = [_depth(assets, lo, p, preset.far) for p in db]
    centres = np.array([p.center for p in db])
    cells = []
    for i, (pose, depth) in enumerate(zip(db, depths)):
        near = np.where(depth <= SEEN_RANGE, depth, 0.0).astype(np.float32)
        pts = _unproject(lo, pose, near)
        seen = np.zeros(len(pts), bool)
        for j in np.flatnonzero(np.linalg.norm(centres - pose.center, axis=1) <= 2 * SEEN_RANGE):
            if j != i:
                rest = ~seen
                seen[rest] |= depth_consistent(pts[rest], db[j].R, db[j].t, lo.params, depths[j],
                                               max_range=SEEN_RANGE)
        cells.append(pts[seen])
    pts = np.concatenate(cells) if cells else np.zeros((0, 3))
    # one sample per cell, the sample itself (a cell's centre lies off the surface)
    _, first = np.unique(np.floor(pts / VOXEL).astype(np.int64), axis=0, return_index=True)
    return pts[np.sort(first)]


def seen_count(seen: np.ndarray, pose: Pose, intr: Intrinsics, depth: np.ndarray) -> int:
    """How many of the database-seen points `seen` `[N x 3]` the view of `pose` (z-depth map
    `depth` `[H x W]` at `intr`) holds depth-consistent within QUERY_RANGE m."""
    return int(depth_consistent(seen, pose.R, pose.t, intr.params, depth, max_range=QUERY_RANGE).sum())


def localizable_query_poses(layout: CityLayout, preset: ScenePreset, seed: int, db: list[Pose],
                            seen: np.ndarray, assets: SceneAssets | None = None) -> tuple[list[Pose], list[int]]:
    """`preset.num_query_poses` poses near the database drive whose true view holds at least
    `preset.min_seen_points` of `seen` (`database_seen_points`) depth-consistent, in the order
    drawn. Returns (poses, seen-point count of each)."""
    from ...core.errors import FuseLocError

    assets = assets or SceneAssets(layout)
    intr = Intrinsics.from_fov(preset.width, preset.height, preset.fov_deg)
    rng = np.random.default_rng([seed, 5])
    poses, counts, tries = [], [], 0
    while len(poses) < preset.num_query_poses:
        tries += 1
        if tries > MAX_TRIES_PER_POSE * preset.num_query_poses:
            raise FuseLocError(f"scene {preset.name}: only {len(poses)} of {preset.num_query_poses} query poses "
                               f"see {preset.min_seen_points} database-seen points after {tries - 1} candidates")
        pose = near_database_pose(layout, preset, rng, f"q{len(poses):04d}.png")
        if pose is None:
            continue
        n = seen_count(seen, pose, intr, _depth(assets, intr, pose, preset.far))
        if n >= preset.min_seen_points:
            poses.append(pose)
            counts.append(n)
    log.info("scene %s: kept %d of %d candidate query poses (>= %d database-seen points in view)",
             preset.name, len(poses), tries, preset.min_seen_points)
    return poses, counts
