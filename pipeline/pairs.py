"""Image pairs to match when the poses are known: frustum covisibility.

Two posed cameras are worth matching if they see the same part of the scene. Without a dense
model we approximate each camera's view frustum by points sampled along its viewing rays (a
pixel grid times a range of depths) and count how many of them land inside the other image,
in front of it. The pair's score is the smaller of the two directed fractions, so a wide view
that contains a small close-up still needs the close-up to see the wide view's content.
Pairs looking in too different directions are dropped (wide-baseline matching fails there
anyway). Small maps are matched exhaustively, as hloc does.
"""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, replace

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from ..core.errors import FuseLocError
from ..core.geometry import camera_center, project

logger = logging.getLogger(__name__)

Pair = tuple[str, str]


@dataclass(frozen=True)
class CovisibilityConfig:
    """How pairs are chosen from poses.

    max_pairs_per_image: best-scoring partners kept per image (a pair kept by either image is
        kept).
    min_overlap: minimum covisibility score in [0, 1] (fraction of frustum samples of one camera
        that project into the other, the smaller of both directions).
    max_view_angle_deg: maximum angle between the two optical axes.
    depth_range: (near, far) sampling depth in world units; None estimates it (see
        `estimate_depth_range`).
    grid: frustum samples per image side (grid x grid rays); depths: samples per ray.
    max_center_distance: cameras farther apart (world units) are never paired; None: no limit.
    max_candidates: only this many nearest camera centres are scored (bounds the cost on
        large maps).
    exhaustive_up_to: maps with at most this many images get all pairs; 0 disables.
    """

    max_pairs_per_image: int = 20
    min_overlap: float = 0.1
    max_view_angle_deg: float = 90.0
    depth_range: tuple[float, float] | None = None
    grid: int = 12
    depths: int = 8
    max_center_distance: float | None = None
    max_candidates: int = 100
    exhaustive_up_to: int = 30


def _posed_images(reconstruction: pycolmap.Reconstruction) -> list[pycolmap.Image]:
    images = [im for im in reconstruction.images.values() if im.has_pose]
    return sorted(images, key=lambda im: im.name)


def exhaustive_pairs(names: list[str]) -> list[Pair]:
    """All unordered pairs of `names`, in sorted order."""
    return list(itertools.combinations(sorted(names), 2))


def estimate_depth_range(reconstruction: pycolmap.Reconstruction) -> tuple[float, float]:
    """A (near, far) depth range for frustum sampling, in world units.

    With 3D points: the 5th-95th percentile of the points' depths over the images observing
    them. Without (a model of poses only): where the optical axes of camera pairs pass closest
    to each other is where they look at; the median depth of those convergence points, times
    [1/3, 3]. Fallback for parallel cameras: 1-20 times the median nearest-centre distance.
    """
    images = _posed_images(reconstruction)
    if len(images) < 2:
        raise FuseLocError("need at least two posed images to estimate a depth range")
    depths = []
    if reconstruction.num_points3D() > 0:
        xyz = {pid: p.xyz for pid, p in reconstruction.points3D.items()}
        for im in images:
            ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
            if ids:
                pts = np.array([xyz[i] for i in ids])
                _, d = project(im.camera, im.cam_from_world(), pts)
                depths.append(d[d > 0])
    if depths and sum(len(d) for d in depths) >= 10:
        d = np.concatenate(depths)
        near, far = np.percentile(d, [5, 95])
        return float(near), float(far)

    centers = np.array([camera_center(im.cam_from_world()) for im in images])
    axes = np.array([im.cam_from_world().rotation.matrix()[2] for im in images])  # optical axes
    spread = float(np.ptp(centers, axis=0).max()) or 1.0
    conv = []
    for i, j in itertools.combinations(range(len(images)), 2):
        # closest points of the lines c_i + s a_i and c_j + u a_j
        b = axes[i] @ axes[j]
        if 1 - b * b < 1e-4:  # (near) parallel axes: no convergence point
            continue
        w = centers[i] - centers[j]
        if np.linalg.norm(w) < 1e-6 * spread:  # one centre (a rig's cameras): their axes meet there, at depth 0
            continue
        s = (b * (axes[j] @ w) - (axes[i] @ w)) / (1 - b * b)
        u = ((axes[j] @ w) - b * (axes[i] @ w)) / (1 - b * b)
        if s > 0 and u > 0:
            conv.extend([s, u])
    if conv:
        med = float(np.median(conv))
        return med / 3, med * 3
    sites = np.unique(np.round(centers / (1e-6 * spread)), axis=0) * (1e-6 * spread)  # a rig's cameras: one site
    if len(sites) < 2:
        raise FuseLocError("every posed image has the same centre: no depth range can be estimated")
    nn = cKDTree(sites).query(sites, k=2)[0][:, 1]
    base = float(np.median(nn)) or 1.0
    return base, 20 * base


def _frustum_samples(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, grid: int,
                     depths: np.ndarray) -> np.ndarray:
    """World points `[grid*grid*len(depths) x 3]` along rays through a pixel grid."""
    u = (np.arange(grid) + 0.5) / grid * camera.width
    v = (np.arange(grid) + 0.5) / grid * camera.height
    pix = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)
    rays = np.c_[camera.cam_from_img(pix), np.ones(len(pix))]  # z = 1
    pts_cam = (rays[None, :, :] * depths[:, None, None]).reshape(-1, 3)
    world_from_cam = cam_from_world.inverse()
    R, t = world_from_cam.rotation.matrix(), world_from_cam.translation
    return pts_cam @ R.T + t


def _inside(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, pts: np.ndarray) -> np.ndarray:
    pix, depth = project(camera, cam_from_world, pts)
    with np.errstate(invalid="ignore"):
        ok = (depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] <= camera.width) & (pix[:, 1] >= 0) & (pix[:, 1] <= camera.height)
    return ok


def covisibility_scores(reconstruction: pycolmap.Reconstruction, config: CovisibilityConfig = CovisibilityConfig()
                        ) -> dict[Pair, float]:
    """Score candidate pairs. Returns {(name0, name1): score} with name0 < name1, for the pairs
    that pass the view-angle test (score may be 0)."""
    images = _posed_images(reconstruction)
    n = len(images)
    if n < 2:
        return {}
    near, far = config.depth_range or estimate_depth_range(reconstruction)
    if not 0 < near < far:
        raise FuseLocError(f"invalid depth range ({near}, {far}): need 0 < near < far")
    depths = np.geomspace(near, far, config.depths)
    poses = [im.cam_from_world() for im in images]
    cams = [im.camera for im in images]
    centers = np.array([camera_center(p) for p in poses])
    axes = np.array([p.rotation.matrix()[2] for p in poses])
    samples = [_frustum_samples(c, p, config.grid, depths) for c, p in zip(cams, poses)]
    k = min(n, config.max_candidates + 1)
    _, nbrs = cKDTree(centers).query(centers, k=k)
    cos_max = np.cos(np.radians(config.max_view_angle_deg))
    scores: dict[Pair, float] = {}
    directed: dict[tuple[int, int], float] = {}
    for i in range(n):
        for j in np.atleast_1d(nbrs[i]):
            j = int(j)
            if j == i or axes[i] @ axes[j] < cos_max:
                continue
            if config.max_center_distance is not None and np.linalg.norm(centers[i] - centers[j]) > config.max_center_distance:
                continue
            for a, b in ((i, j), (j, i)):
                if (a, b) not in directed:
                    directed[(a, b)] = float(_inside(cams[b], poses[b], samples[a]).mean())
            a, b = sorted((i, j), key=lambda x: images[x].name)
            scores[(images[a].name, images[b].name)] = min(directed[(i, j)], directed[(j, i)])
    return scores


def pairs_from_covisibility(reconstruction: pycolmap.Reconstruction, max_pairs_per_image: int | None = None,
                            min_overlap: float | None = None, max_view_angle_deg: float | None = None,
                            exhaustive: bool | None = None,
                            config: CovisibilityConfig | None = None) -> list[Pair]:
    """Image pairs (name0 < name1, sorted) whose view frusta overlap, from the model's poses.

    `exhaustive`: True gives all pairs, False never does, None (default) all pairs when the map
    has at most `config.exhaustive_up_to` images. Keyword arguments that are not None override
    the matching `config` fields (defaults: CovisibilityConfig()).
    """
    overrides = {"max_pairs_per_image": max_pairs_per_image, "min_overlap": min_overlap,
                 "max_view_angle_deg": max_view_angle_deg}
    config = replace(config or CovisibilityConfig(), **{k: v for k, v in overrides.items() if v is not None})
    names = [im.name for im in _posed_images(reconstruction)]
    if exhaustive or (exhaustive is None and len(names) <= config.exhaustive_up_to):
        pairs = exhaustive_pairs(names)
        logger.info("%d images: %d exhaustive pairs", len(names), len(pairs))
        return pairs
    scores = covisibility_scores(reconstruction, config)
    partners: dict[str, list[tuple[float, str]]] = {name: [] for name in names}
    for (a, b), s in scores.items():
        if s >= config.min_overlap:
            partners[a].append((s, b))
            partners[b].append((s, a))
    keep = set()
    for name, cands in partners.items():
        for _, other in sorted(cands, key=lambda c: (-c[0], c[1]))[: config.max_pairs_per_image]:
            keep.add(tuple(sorted((name, other))))
    pairs = sorted(keep)
    logger.info("%d images: %d covisible pairs (%.1f per image)", len(names), len(pairs),
                2 * len(pairs) / max(len(names), 1))
    return pairs
