"""Incremental map geometry: new posed database images join a triangulated map (no Ray).

`update_map_geometry` is the stage function. It takes a map run folder written by
`triangulate_map` (its `model/` and `map.json`) and a COLMAP model holding the new images with
their poses, and writes an updated map run folder:

1. the new images are checked (pose present, camera size equal to the image file's size, name
   not in the map) before any work starts;
2. their local features go into the map's FeatureStore (the same configuration, from map.json);
3. pairs are formed between the new images and their covisible old and new images only
   (`pairs_for_new_images`): old-old pairs are never matched again;
4. each pair is matched and verified against the known poses (triangulation.verify_matches);
5. COLMAP's incremental triangulator runs on the new images only, with the existing points in
   the reconstruction: a new image's keypoint matching an observed old keypoint continues that
   point's track, other correspondences create new points (which may also observe old images'
   keypoints that had no point). Existing points keep their id, position and old observations:
   no bundle adjustment, retriangulation or track merging runs over them, so the codebook can
   add the new observations' descriptors to the stored sums without recomputing the old ones.
6. new observations are filtered like the full build filters (reprojection error, triangulation
   angle, track length), touching only new points and new observations.

Why the result differs from a from-scratch `triangulate_map` over the union (the tests measure
it): the full build runs COLMAP's global refinement (track completion and merging,
retriangulation, fixed-pose bundle adjustment of point positions, then filtering) over all
points, in its own image order. The update keeps old points where they were, never merges an
old track with another, and creates new points from the new images' correspondences only. Where
both triangulate the same track, the codebook entry (sum and count of fused descriptors) is the
same, because it depends on the track only.

Written layout (`MapPaths` of `out_dir`): `model/` (the updated COLMAP model; image points2D are
the stored keypoints, as for `triangulate_map`), `pairs.txt` (the new pairs), `map.json` (the
parent's configuration, the new statistics, and an `update` section), `update.npz`
(`NewObservations`: what changed, for the codebook update).
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from ..core.errors import FuseLocError
from ..core.features import FeatureConfig
from .pairs import CovisibilityConfig, Pair, exhaustive_pairs, pairs_from_covisibility
from .triangulation import (
    MapPaths,
    TriangulationConfig,
    _load_reference,
    _pipeline_options,
    calibrated_two_view_geometry,
    verify_matches,
)

logger = logging.getLogger(__name__)

UPDATE_FILE = "update.npz"


class MapUpdateError(FuseLocError, ValueError):
    """New images cannot join the map: missing pose, camera that does not fit the image, a name
    already in the map, or a map folder without what an update needs."""


@dataclass
class NewObservations:
    """What an update added to a map.

    new_image_ids `[K]` int64: the new database images (pycolmap ids, increasing).
    point_ids `[B]` int64, image_ids `[B]` int64, point2D_idxs `[B]` int64: the new observations
        (point `point_ids[b]` seen by keypoint `point2D_idxs[b]` of image `image_ids[b]`), of
        touched old points (always by a new image) and of new points (by any image).
    touched_point_ids `[T]` int64: old points that gained observations (increasing).
    new_point_ids `[Q]` int64: points created by the update (increasing, all larger than every
        old point id, so they append to the codebook).
    """

    new_image_ids: np.ndarray
    point_ids: np.ndarray
    image_ids: np.ndarray
    point2D_idxs: np.ndarray
    touched_point_ids: np.ndarray
    new_point_ids: np.ndarray

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v, np.int64) for k, v in self.__dict__.items()})
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "NewObservations":
        from ..core.errors import FormatError

        try:
            with np.load(path, allow_pickle=False) as data:
                return cls(**{k: data[k] for k in cls.__dataclass_fields__})
        except (OSError, KeyError, ValueError) as e:
            raise FormatError(path, None, f"not a map update record ({type(e).__name__}: {e})") from None


# -- checks ------------------------------------------------------------------------------------

def check_new_images(map_rec: pycolmap.Reconstruction, new_rec: pycolmap.Reconstruction,
                     images_root: str | Path, where: str = "new images") -> list[str]:
    """The new images' names (sorted) after checking each can join the map: it has a pose, its
    camera's size is the image file's size, and its name is not in the map. Raises
    MapUpdateError naming every offending image (so a user fixes them in one go)."""
    from ..storage.images import image_size

    if new_rec.num_images() == 0:
        raise MapUpdateError(f"{where}: no images to add")
    problems = []
    for image in sorted(new_rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            problems.append(f"{image.name!r} has no pose (an update needs known poses)")
            continue
        if map_rec.find_image_with_name(image.name) is not None:
            problems.append(f"{image.name!r} is already in the map")
            continue
        camera = image.camera
        path = Path(images_root) / image.name
        try:
            size = tuple(image_size(path))
        except FuseLocError as e:
            problems.append(f"{image.name!r}: {e}")
            continue
        if size != (camera.width, camera.height):
            problems.append(f"{image.name!r}: camera {camera.camera_id} is {camera.width} x {camera.height} but "
                            f"the image file is {size[0]} x {size[1]} (camera mismatched)")
    if problems:
        raise MapUpdateError(f"{where}: {len(problems)} image(s) cannot join the map: " + "; ".join(problems))
    return sorted(im.name for im in new_rec.images.values())


def read_map_info(map_dir: str | Path) -> dict:
    """The map run's map.json (MapUpdateError if the folder is not a triangulated map)."""
    paths = MapPaths(Path(map_dir))
    if not paths.info.is_file() or not paths.model.is_dir():
        raise MapUpdateError(f"{map_dir} is not a map run folder (needs map.json and model/ from triangulate_map)")
    try:
        return json.loads(paths.info.read_text())
    except json.JSONDecodeError as e:
        from ..core.errors import FormatError

        raise FormatError(paths.info, e.lineno, f"not valid JSON: {e.msg}") from None


# -- pairs -------------------------------------------------------------------------------------

def pairs_for_new_images(union: pycolmap.Reconstruction, new_names: list[str],
                         config: CovisibilityConfig = CovisibilityConfig()) -> list[Pair]:
    """Pairs (name0 < name1, sorted) between the new images and their covisible old and new
    images; never two old images.

    Small maps (union at most `config.exhaustive_up_to` images) pair each new image with every
    other image, as a from-scratch build of the union would. Larger ones score covisibility on
    the new images and their `config.max_candidates` nearest old camera centres only, so the
    cost follows the number of new images, not the map's size.
    """
    new = set(new_names)
    if union.num_images() <= config.exhaustive_up_to:
        names = [im.name for im in union.images.values()]
        return [p for p in exhaustive_pairs(names) if p[0] in new or p[1] in new]
    from scipy.spatial import cKDTree

    from ..core.geometry import camera_center

    images = [im for im in union.images.values() if im.has_pose]
    centers = np.array([camera_center(im.cam_from_world()) for im in images])
    new_idx = [i for i, im in enumerate(images) if im.name in new]
    k = min(len(images), config.max_candidates + 1)
    _, nbrs = cKDTree(centers).query(centers[new_idx], k=k)
    keep = sorted(set(new_idx) | set(np.atleast_2d(nbrs).reshape(-1).tolist()))
    sub = pycolmap.Reconstruction()
    for i in keep:  # a poses-only neighbourhood of the new images
        im = images[i]
        if im.camera_id not in sub.cameras:
            sub.add_camera_with_trivial_rig(im.camera)
        sub.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                                         im.cam_from_world())
    pairs = pairs_from_covisibility(sub, exhaustive=False, config=config)
    return [p for p in pairs if p[0] in new or p[1] in new]


# -- triangulation -----------------------------------------------------------------------------

def _filter_new_observations(rec: pycolmap.Reconstruction, manager: pycolmap.ObservationManager,
                             new_image_ids: set[int], max_old_id: int, max_error_px: float) -> int:
    """Delete new images' observations of old points that reproject worse than `max_error_px`
    (COLMAP's triangulator continues tracks on an angular threshold; the full build's bundle
    adjustment filter is in pixels). Old observations are never touched."""
    from ..core.geometry import project

    removed = 0
    for image_id in sorted(new_image_ids):
        image = rec.image(image_id)
        idxs = [i for i, p in enumerate(image.points2D) if p.has_point3D() and p.point3D_id <= max_old_id]
        if not idxs:
            continue
        xyz = np.array([rec.point3D(image.points2D[i].point3D_id).xyz for i in idxs])
        xy = np.array([image.points2D[i].xy for i in idxs])
        pix, depth = project(image.camera, image.cam_from_world(), xyz)
        err = np.where(depth > 0, np.linalg.norm(pix - xy, axis=1), np.inf)
        for i in np.asarray(idxs)[~(err <= max_error_px)]:
            manager.delete_observation(image_id, int(i))  # old points keep >= 2 old observations
            removed += 1
    return removed


def triangulate_new_images(union: pycolmap.Reconstruction, new_image_ids: list[int], verified: dict[tuple[int, int], np.ndarray],
                           config: TriangulationConfig, scale: float) -> NewObservations:
    """In place: triangulate the new images into `union` (old points present) from the verified
    matches {(image_id0, image_id1): [M x 2] point2D indices}. Returns what changed.

    Raises MapUpdateError if an old point lost an observation or vanished (the codebook update
    relies on old tracks only growing, by new images' observations)."""
    # Bookkeeping stays out of Python loops over the whole map: only the new images' points2D
    # and the new points are walked; counts done in C++ prove nothing else changed.
    old_ids = np.fromiter(union.point3D_ids(), dtype=np.int64)
    old_ids.sort()
    max_old = int(old_ids[-1]) if len(old_ids) else -1
    old_observations = union.compute_num_observations()
    graph = pycolmap.CorrespondenceGraph()
    # COLMAP's ObservationManager indexes every image of the reconstruction in the graph (an
    # entry per image: cheap); only the new pairs carry correspondences.
    for image_id in sorted(union.reg_image_ids()):
        graph.add_image(image_id, union.image(image_id).num_points2D())
    for (id0, id1), inliers in verified.items():
        graph.add_two_view_geometry(id0, id1, calibrated_two_view_geometry(union.image(id0), union.image(id1), inliers))
    graph.finalize()
    manager = pycolmap.ObservationManager(union, graph)
    triangulator = pycolmap.IncrementalTriangulator(graph, union, manager)
    options = _pipeline_options(config, scale).triangulation
    for image_id in tqdm(new_image_ids, desc="triangulate new images", unit="image"):
        triangulator.triangulate_image(options, int(image_id))

    new_set = set(map(int, new_image_ids))
    n_bad = _filter_new_observations(union, manager, new_set, max_old, config.filter_max_reproj_error * scale)
    created = {p for p in union.point3D_ids() if p > max_old}
    if created:
        max_err = (config.final_max_reproj_error or config.filter_max_reproj_error) * scale
        manager.filter_points3D_with_large_reprojection_error(max_err, created)
        created = {p for p in created if union.exists_point3D(p)}
        manager.filter_points3D_with_small_triangulation_angle(config.min_tri_angle_deg, created)
        for pid in [p for p in created if union.exists_point3D(p)]:
            if union.point3D(pid).track.length() < config.min_track_length:
                union.delete_point3D(pid)
    new_ids = np.array(sorted(p for p in union.point3D_ids() if p > max_old), dtype=np.int64)
    logger.info("update triangulation: %d new points, %d new observations of old points rejected (> %.1f px)",
                len(new_ids), n_bad, config.filter_max_reproj_error * scale)

    rows_p, rows_i, rows_k = [], [], []
    for image_id in sorted(new_set):  # new observations of old points: only new images add them
        for idx, p in enumerate(union.image(image_id).points2D):
            if p.has_point3D() and p.point3D_id <= max_old:
                rows_p.append(p.point3D_id), rows_i.append(image_id), rows_k.append(idx)
    touched = np.unique(np.array(rows_p, np.int64))
    added_to_old = len(rows_p)
    new_observations = 0
    for pid in new_ids:
        for e in union.point3D(int(pid)).track.elements:
            rows_p.append(int(pid)), rows_i.append(e.image_id), rows_k.append(e.point2D_idx)
            new_observations += 1
    old_now = union.compute_num_observations() - new_observations
    # no old point deleted or merged away, and old points hold their old observations plus
    # exactly the new images' ones (no point moves either: nothing here refines positions)
    if union.num_points3D() - len(new_ids) != len(old_ids) or old_now != old_observations + added_to_old:
        raise MapUpdateError(f"the update changed old points beyond adding new images' observations "
                             f"({len(old_ids)} -> {union.num_points3D() - len(new_ids)} old points, "
                             f"{old_observations} -> {old_now} of their observations)")
    order = np.lexsort((np.array(rows_k, np.int64), np.array(rows_i, np.int64))) if rows_p else np.zeros(0, np.int64)
    return NewObservations(
        new_image_ids=np.array(sorted(new_set), dtype=np.int64),
        point_ids=np.array(rows_p, np.int64)[order], image_ids=np.array(rows_i, np.int64)[order],
        point2D_idxs=np.array(rows_k, np.int64)[order], touched_point_ids=touched,
        new_point_ids=new_ids)


def update_map_geometry(map_dir: str | Path, new_images, images_root: str | Path, out_dir: str | Path,
                        pairs=None, covisibility: CovisibilityConfig = CovisibilityConfig(),
                        config: TriangulationConfig | None = None) -> Path:
    """Add posed database images to a triangulated map; returns the updated model folder.

    map_dir: a map run folder from `triangulate_map` (or an earlier update): `model/`, `map.json`
        (its feature, matcher and triangulation settings are reused, and its feature store).
    new_images: COLMAP model folder (or pycolmap.Reconstruction) holding the new images with
        their poses and cameras; points in it are ignored.
    images_root: folder the image names (old and new) are relative to.
    out_dir: the updated map run folder (MapPaths layout; must differ from map_dir: the parent
        map stays as it was, for the codebook version it belongs to).
    pairs: None (new-vs-covisible, `pairs_for_new_images`) or a list of (name0, name1), each
        with at least one new image.
    config: triangulation settings (default: the map's own, from map.json).
    Writes `update.npz` (NewObservations) beside the model.
    """
    from ..storage.colmap import add_posed_image, model_stats, read_model, write_model
    from ..storage.feature_store import FeatureStore
    from ..storage.pairs import write_pairs
    from .features.extract import extract_features
    from .matchers import MatcherConfig, get_matcher
    from .triangulation import resize_factor

    t_start = time.perf_counter()
    parent, out = MapPaths(Path(map_dir)), MapPaths(Path(out_dir))
    if out.root.resolve() == parent.root.resolve():
        raise MapUpdateError(f"the updated map must go to another folder than its parent {parent.root}")
    info = read_map_info(parent.root)
    feature_config = FeatureConfig(**info["feature"])
    matcher_config = MatcherConfig(**info["matcher"]) if isinstance(info["matcher"], dict) else MatcherConfig(info["matcher"])
    config = config or TriangulationConfig(**info["triangulation"])
    feature_root = Path(info["features"])
    if feature_root.name != feature_config.tag:
        raise MapUpdateError(f"{parent.info}: feature store {feature_root} is not named after its features "
                             f"({feature_config.tag})")

    union = read_model(parent.model)
    new_rec = _load_reference(new_images)
    new_names = check_new_images(union, new_rec, images_root)
    logger.info("update of %s: %d new images (%d in the map)", parent.root, len(new_names), union.num_images())
    extract_features(images_root, new_names, feature_config, feature_root.parent)
    store = FeatureStore(feature_root)
    new_by_name = {im.name: im for im in new_rec.images.values()}
    new_ids = [add_posed_image(union, n, new_by_name[n].camera, new_by_name[n].cam_from_world(), store.get(n).keypoints)
               for n in new_names]
    scale = resize_factor(feature_config, union)
    if not np.isclose(scale, float(info.get("resize_factor", scale))):
        raise MapUpdateError(f"new images change the map's detector scale ({info['resize_factor']} -> {scale}): "
                             "their cameras are larger than the map's")

    if pairs is None:
        pair_list = pairs_for_new_images(union, new_names, covisibility)
    else:
        pair_list = [tuple(p) for p in pairs]
        bad = [p for p in pair_list if p[0] not in new_by_name and p[1] not in new_by_name]
        if bad:
            raise MapUpdateError(f"{len(bad)} pairs have no new image, e.g. {bad[0]} (old pairs are not re-matched)")
    out.root.mkdir(parents=True, exist_ok=True)
    write_pairs(pair_list, out.pairs)

    images = {im.name: im for im in union.images.values()}
    unknown = sorted({n for p in pair_list for n in p} - images.keys())
    if unknown:
        raise MapUpdateError(f"{len(unknown)} paired images are neither in the map nor new, e.g. {unknown[0]!r}")
    matcher = get_matcher(matcher_config)
    verified: dict[tuple[int, int], np.ndarray] = {}
    n_matches = n_inliers = 0
    for name0, name1 in tqdm(pair_list, desc=f"match ({matcher_config.name}) + verify", unit="pair"):
        f0, f1 = store.get(name0), store.get(name1)
        matches = np.asarray(matcher.match(f0, f1), dtype=np.int64).reshape(-1, 2)
        inliers = verify_matches(f0, f1, matches, images[name0], images[name1], config.max_epipolar_error * scale)
        n_matches, n_inliers = n_matches + len(matches), n_inliers + len(inliers)
        if len(inliers) >= config.min_inliers:
            verified[(images[name0].image_id, images[name1].image_id)] = inliers
    logger.info("%d new pairs: %d matches, %d verified; %d pairs used", len(pair_list), n_matches, n_inliers, len(verified))

    # (the new images' points2D are their stored keypoints by construction: add_posed_image)
    changes = triangulate_new_images(union, new_ids, verified, config, scale)

    tmp_model = out.root / "model.tmp"
    shutil.rmtree(tmp_model, ignore_errors=True)
    write_model(union, tmp_model)
    shutil.rmtree(out.model, ignore_errors=True)
    tmp_model.replace(out.model)
    changes.save(out.root / UPDATE_FILE)
    stats = model_stats(union)
    out_info = dict(info)
    out_info.update({
        "stats": stats, "pairs": len(pair_list), "matches": n_matches, "verified_matches": n_inliers,
        "seconds": round(time.perf_counter() - t_start, 2),
        "update": {"parent": str(parent.root.resolve()), "new_images": new_names,
                   "new_points": int(len(changes.new_point_ids)), "touched_points": int(len(changes.touched_point_ids)),
                   "new_observations": int(len(changes.point_ids))},
    })
    out.info.write_text(json.dumps(out_info, indent=2, default=str))
    logger.info("updated map %s: %d new points, %d touched, %d new observations (%s)", out.model,
                len(changes.new_point_ids), len(changes.touched_point_ids), len(changes.point_ids), stats)
    return out.model
