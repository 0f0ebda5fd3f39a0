"""Camera paths through the city: a database vehicle on the streets, and query poses off its path.

Poses are returned as (name, R `[3 x 3]`, t `[3]`) with cam_from_world = (R, t) in pycolmap's
convention (camera looks along +z, x right, y down).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .layout import CityLayout
from .presets import ScenePreset


@dataclass(frozen=True)
class Pose:
    name: str
    R: np.ndarray  # [3 x 3] cam_from_world rotation
    t: np.ndarray  # [3] cam_from_world translation

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def look(center, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) for a camera at `center` with heading `yaw` (radians from +x towards
    +y), `pitch` (up positive) and `roll` about the optical axis."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    dn = np.cross(f, r)  # (r, d, f) right-handed: r x d = f
    c, s = np.cos(roll), np.sin(roll)
    r, dn = c * r + s * dn, -s * r + c * dn
    R = np.stack([r, dn, f])
    return R, -R @ np.asarray(center, np.float64)


def faces_city(layout: CityLayout, center: np.ndarray, yaw: float, reach: float = 12.0) -> bool:
    """Whether a camera looks into the city rather than out over the open land beyond the outer
    streets: the point `reach` m ahead must lie within the city's extent."""
    ex, ey = layout.extent
    p = np.asarray(center[:2]) + reach * np.array([np.cos(yaw), np.sin(yaw)])
    return bool(0 < p[0] < ex and 0 < p[1] < ey)


def street_lines(layout: CityLayout, which: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Centre lines of the streets as (start, end) points, driven in alternating directions.
    which: "all" or "middle" (one street along x through the middle of the city)."""
    P, S = layout.period, layout.street_width
    ex, ey = layout.extent
    nbx, nby = layout.blocks
    lines = []
    if which == "middle":
        k = nby // 2
        y = k * P + S / 2
        return [(np.array([S / 2, y]), np.array([ex - S / 2, y]))]
    for k in range(nby + 1):
        y = k * P + S / 2
        a, b = np.array([S / 2, y]), np.array([ex - S / 2, y])
        lines.append((a, b) if k % 2 == 0 else (b, a))
    for k in range(nbx + 1):
        x = k * P + S / 2
        a, b = np.array([x, S / 2]), np.array([x, ey - S / 2])
        lines.append((a, b) if k % 2 == 0 else (b, a))
    return lines


def database_poses(layout: CityLayout, preset: ScenePreset) -> list[Pose]:
    """The vehicle keeps to the right lane; one shot per `db_step` m for each camera yaw."""
    lane = (layout.street_width - 2 * layout.sidewalk_width) / 4
    poses = []
    pos_i = 0
    for a, b in street_lines(layout, preset.db_streets):
        v = b - a
        length = np.linalg.norm(v)
        fwd = v / length
        right = np.array([fwd[1], -fwd[0]])
        yaw0 = np.arctan2(fwd[1], fwd[0])
        n = int(length // preset.db_step) + 1
        off = (length - (n - 1) * preset.db_step) / 2
        for k in range(n):
            p = a + fwd * (off + k * preset.db_step) + right * lane
            c = np.array([p[0], p[1], preset.db_height])
            for ci, yaw in enumerate(preset.db_yaws):
                if not faces_city(layout, c, yaw0 + np.radians(yaw)):
                    continue  # nothing but open land to see
                R, t = look(c, yaw0 + np.radians(yaw), np.radians(preset.db_pitch_deg))
                poses.append(Pose(f"db/{pos_i:05d}_c{ci}.png", R, t))
            pos_i += 1
    return poses


def query_poses(layout: CityLayout, preset: ScenePreset, seed: int) -> list[Pose]:
    """Poses off the database path: random places along the same streets, 1-6 m sideways (other
    lane, sidewalk), pedestrian height 1.4-1.8 m, headings within ~25 degrees of a database
    camera's, pitch and roll jitter. Names are `q{index:04d}` (the condition adds a folder)."""
    rng = np.random.default_rng([seed, 2])
    lines = street_lines(layout, preset.db_streets)
    lengths = np.array([np.linalg.norm(b - a) for a, b in lines])
    lane = (layout.street_width - 2 * layout.sidewalk_width) / 4
    half = layout.street_width / 2 - 0.5
    poses = []
    while len(poses) < preset.num_query_poses:
        li = int(rng.choice(len(lines), p=lengths / lengths.sum()))
        a, b = lines[li]
        fwd = (b - a) / lengths[li]
        right = np.array([fwd[1], -fwd[0]])
        along = rng.uniform(0.1, 0.9) * lengths[li]
        lateral = np.clip(lane + rng.choice([-1, 1]) * rng.uniform(1.0, 6.0), -half, half)
        p = a + fwd * along + right * lateral
        c = np.array([p[0], p[1], rng.uniform(1.4, 1.8)])
        yaw = np.arctan2(fwd[1], fwd[0]) + np.radians(float(rng.choice(preset.db_yaws)) + rng.uniform(-25, 25))
        pitch, roll = np.radians(rng.uniform(-3, 8)), np.radians(rng.uniform(-3, 3))
        if not faces_city(layout, c, yaw):
            continue
        R, t = look(c, yaw, pitch, roll)
        poses.append(Pose(f"q{len(poses):04d}.png", R, t))
    return poses


def near_database_pose(layout: CityLayout, preset: ScenePreset, rng: np.random.Generator, name: str) -> Pose | None:
    """One candidate query pose where the database drove: a random place along the driven
    streets (every place lies within db_step / 2 of a database position), within 2.5 m of the
    database lane sideways (kept on the street), pedestrian height 1.4-1.8 m, heading within 20
    degrees of a database camera's, pitch and roll jitter. None when it looks out of the city.
    The benchmark presets keep only candidates that see mapped structure (`coverage`)."""
    lines = street_lines(layout, preset.db_streets)
    lengths = np.array([np.linalg.norm(b - a) for a, b in lines])
    lane = (layout.street_width - 2 * layout.sidewalk_width) / 4
    half = layout.street_width / 2 - 0.5
    li = int(rng.choice(len(lines), p=lengths / lengths.sum()))
    a, b = lines[li]
    fwd = (b - a) / lengths[li]
    right = np.array([fwd[1], -fwd[0]])
    along = rng.uniform(0.05, 0.95) * lengths[li]
    lateral = np.clip(lane + rng.uniform(-2.5, 2.5), -half, half)
    p = a + fwd * along + right * lateral
    c = np.array([p[0], p[1], rng.uniform(1.4, 1.8)])
    yaw = np.arctan2(fwd[1], fwd[0]) + np.radians(float(rng.choice(preset.db_yaws)) + rng.uniform(-20, 20))
    pitch, roll = np.radians(rng.uniform(-3, 8)), np.radians(rng.uniform(-3, 3))
    if not faces_city(layout, c, yaw):
        return None
    R, t = look(c, yaw, pitch, roll)
    return Pose(name, R, t)
