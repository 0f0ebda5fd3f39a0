"""Re-express a shipped SfM model (Cambridge, Aachen) in terms of our own local features.

Such models come with their own keypoints (often SIFT at another resolution); the codebook
needs each observation to be a keypoint of the chosen feature, with its descriptor. We detect
features on every registered image and move each SfM observation to the nearest detected
keypoint within `radius_px` (original pixels). A keypoint serves at most one observation:
conflicts go to the closest observation (greedy over all candidate pairs by distance, so the
loser may still take its second-nearest keypoint). Observations without a keypoint are dropped,
then points left with fewer than `min_track_length` observations. 3D positions are kept as
they are (no re-triangulation): the shipped model's geometry is the reference.

The written model's points2D are exactly the stored keypoints of each image, in order, as for
`triangulate_map`.
"""
from __future__ import annotations

import json
import logging
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from ..core.errors import ConfigError, FuseLocError
from ..core.features import FeatureConfig

logger = logging.getLogger(__name__)

_CANDIDATES = 4  # keypoints considered per observation when resolving conflicts


def assign_nearest(observations: np.ndarray, keypoints: np.ndarray, radius_px: float) -> np.ndarray:
    """One-to-one assignment of observations `[M x 2]` to keypoints `[N x 2]` within a radius.

    Returns `[M]` int64: the keypoint index of each observation, -1 where none is free within
    `radius_px`. Greedy by increasing distance over each observation's nearest candidates.
    """
    m = len(observations)
    result = np.full(m, -1, dtype=np.int64)
    if m == 0 or len(keypoints) == 0:
        return result
    k = min(_CANDIDATES, len(keypoints))
    dist, idx = cKDTree(keypoints).query(observations, k=k, distance_upper_bound=radius_px)
    dist, idx = dist.reshape(m, k), idx.reshape(m, k)
    obs = np.repeat(np.arange(m), k)
    dist, idx = dist.ravel(), idx.ravel()
    valid = np.isfinite(dist)  # cKDTree marks "none within the radius" by inf / index N
    obs, dist, idx = obs[valid], dist[valid], idx[valid]
    taken = np.zeros(len(keypoints), dtype=bool)
    order = np.argsort(dist, kind="stable")
    for o, kp in zip(obs[order].tolist(), idx[order].tolist()):
        if result[o] < 0 and not taken[kp]:
            result[o] = kp
            taken[kp] = True
    return result


def attach_observations(sfm: pycolmap.Reconstruction, keypoints: dict[str, np.ndarray], radius_px: float = 5.0,
                        min_track_length: int = 2) -> pycolmap.Reconstruction:
    """A copy of `sfm` whose images' points2D are `keypoints[name]` `[N x 2]` and whose tracks
    refer to them (see module doc). Point ids, positions and colours are kept."""
    if not radius_px > 0:
        raise ConfigError(f"radius_px must be > 0, got {radius_px}")
    if min_track_length < 1:
        raise ConfigError(f"min_track_length must be >= 1, got {min_track_length}")
    # new_track[point3D_id] = [(image_id, keypoint index), ...]
    new_tracks: dict[int, list[tuple[int, int]]] = {pid: [] for pid in sfm.points3D}
    for image in sfm.images.values():
        if image.name not in keypoints:
            continue
        obs = [(i, p.xy, p.point3D_id) for i, p in enumerate(image.points2D) if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[1] for o in obs], dtype=np.float64)
        assigned = assign_nearest(xy, np.asarray(keypoints[image.name], dtype=np.float64), radius_px)
        for (_, _, pid), kp in zip(obs, assigned):
            if kp >= 0:
                new_tracks[pid].append((image.image_id, int(kp)))

    out = pycolmap.Reconstruction(sfm)
    out.delete_all_points2D_and_points3D()
    for image_id in list(out.images):
        image = out.image(image_id)
        kp = np.asarray(keypoints.get(image.name, np.zeros((0, 2))), dtype=np.float64)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in kp])
    for pid, elements in new_tracks.items():
        if len(elements) < min_track_length:
            continue
        track = pycolmap.Track()
        for image_id, kp in elements:
            track.add_element(image_id, kp)
        point = pycolmap.Point3D()
        point.xyz = sfm.points3D[pid].xyz
        point.color = sfm.points3D[pid].color
        point.track = track
        out.add_point3D_with_id(pid, point)
    out.update_point_3d_errors()
    return out


def attach_features_to_model(images_root: str | Path, sfm_model, feature_config: FeatureConfig,
                             out_dir: str | Path, radius_px: float = 5.0, min_track_length: int = 2,
                             feature_dir: str | Path | None = None) -> Path:
    """Attach freshly detected features to a shipped SfM model. Returns the written model folder.

    Layout: `out_dir/attach-{feature.tag}-r{radius}/` with `features/{feature.tag}/` (resumable
    FeatureStore; `feature_dir` replaces `features/`), `model/` (returned) and `map.json`. `radius_px` is in original pixels.
    """
    from ..storage.colmap import model_stats, read_model, write_model
    from ..storage.feature_store import FeatureStore
    from .features.extract import extract_features

    sfm = pycolmap.Reconstruction(sfm_model) if isinstance(sfm_model, pycolmap.Reconstruction) else read_model(sfm_model)
    if sfm.num_points3D() == 0:
        raise FuseLocError("the SfM model has no 3D points to attach features to")
    root = Path(out_dir) / f"attach-{feature_config.tag}-r{radius_px:g}"
    root.mkdir(parents=True, exist_ok=True)
    names = sorted(im.name for im in sfm.images.values() if im.has_pose)
    feature_root = extract_features(images_root, names, feature_config,
                                    feature_dir if feature_dir is not None else root / "features")
    store = FeatureStore(feature_root)
    keypoints = {name: store.get(name).keypoints for name in tqdm(names, desc="load keypoints", unit="image")}

    out = attach_observations(sfm, keypoints, radius_px, min_track_length)
    n_obs_before = sum(p.track.length() for p in sfm.points3D.values())
    n_obs_after = sum(p.track.length() for p in out.points3D.values())
    logger.info("attached %d of %d observations (%.0f%%), kept %d of %d points", n_obs_after, n_obs_before,
                100 * n_obs_after / max(n_obs_before, 1), out.num_points3D(), sfm.num_points3D())

    model_dir = root / "model"
    tmp = root / "model.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    write_model(out, tmp)
    shutil.rmtree(model_dir, ignore_errors=True)
    tmp.replace(model_dir)
    stats = model_stats(out)
    (root / "map.json").write_text(json.dumps({
        "feature": asdict(feature_config), "radius_px": radius_px, "min_track_length": min_track_length,
        "features": str(Path(feature_root).resolve()), "observations_before": n_obs_before, "observations_after": n_obs_after,
        "points_before": sfm.num_points3D(), "stats": stats}, indent=2, default=str))
    logger.info("model %s: %s", model_dir, stats)
    return model_dir
