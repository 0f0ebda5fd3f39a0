"""Map geometry from known poses: features -> pairs -> matches -> verification -> 3D points.

`triangulate_map` is the stage function (hloc's `triangulation.main` in spirit), a chain of
stages that the Ray job (jobs/map_geometry.py) runs too, its stages 1 and 2 sharded over workers:

0. `plan_map`: check the reference, choose the pairs, write `pairs.txt`;
1. `extract_map_features`: local features into the FeatureStore (resumable);
2. `match_and_verify`: match pairs and verify the matches against the known poses;
3. `write_database`: keypoints, matches and verified geometries into COLMAP's database;
4. `triangulate_database`: COLMAP's point triangulator, filters, `model/` and `map.json`.

Geometric verification uses the known relative pose of each pair rather than estimating a
fundamental matrix: a match is an inlier when its Sampson distance to the ground-truth epipolar
geometry is below a pixel threshold. With exact poses that is both cheaper and more robust (RANSAC on F can
lock onto a dominant plane or a repeated structure). COLMAP's point triangulator then builds and
merges tracks with the poses held fixed.

The written model's image `points2D` are exactly the stored keypoints of that image, in order:
observation (image, point2D_idx) is keypoint `point2D_idx` of `FeatureStore(features).get(image)`.
The codebook relies on this to look up each observation's local descriptor.

Pixel thresholds in `TriangulationConfig` are in pixels of the image the detector saw (after
`FeatureConfig.resize_max`), because that is the scale of keypoint noise; they are converted to
original-image pixels (the model's unit) with the map's resize factor.

Run layout (`MapPaths`), under `out_dir/map-{feature.tag}-{matcher}/`: `features/{feature.tag}/`
(the resumable FeatureStore; map.json's "features" names it), `pairs.txt`, `database.db`
(COLMAP), `model/` (the COLMAP model, returned), `map.json` (configuration, resize factor,
model statistics); the Ray job adds its resumable work folder `geometry/`.
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from ..core.errors import ConfigError, FuseLocError
from ..core.features import FeatureConfig, LocalFeatures
from .pairs import pairs_from_covisibility

logger = logging.getLogger(__name__)

_FEATURE_CACHE = 64  # images whose features stay loaded while matching


@dataclass(frozen=True)
class TriangulationConfig:
    """Verification and triangulation settings (pixels at the detector's resolution, see module doc).

    max_epipolar_error: Sampson distance for a match to count as an inlier of the known pose.
    min_inliers: pairs with fewer verified matches are not used.
    min_tri_angle_deg: smallest triangulation angle for creating and keeping a point.
    merge_max_reproj_error / complete_max_reproj_error: COLMAP's thresholds for merging tracks
        and adding observations to existing tracks.
    filter_max_reproj_error: COLMAP's observation filter after (fixed-pose) bundle adjustment.
    ignore_two_view_tracks: COLMAP's default: do not create points seen by two images only.
    final_max_reproj_error: optional last filter (None: off), after triangulation.
    min_track_length: points with fewer observations are dropped in the final pass.
    """

    max_epipolar_error: float = 4.0
    min_inliers: int = 15
    min_tri_angle_deg: float = 1.5
    merge_max_reproj_error: float = 4.0
    complete_max_reproj_error: float = 4.0
    filter_max_reproj_error: float = 4.0
    ignore_two_view_tracks: bool = True
    final_max_reproj_error: float | None = None
    min_track_length: int = 2

    def __post_init__(self):
        for name in ("max_epipolar_error", "merge_max_reproj_error", "complete_max_reproj_error",
                     "filter_max_reproj_error", "min_tri_angle_deg"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"TriangulationConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.final_max_reproj_error is not None and not self.final_max_reproj_error > 0:
            raise ConfigError(f"TriangulationConfig.final_max_reproj_error must be > 0, got {self.final_max_reproj_error}")
        if self.min_inliers < 1 or self.min_track_length < 2:
            raise ConfigError("TriangulationConfig needs min_inliers >= 1 and min_track_length >= 2")


#: The map preset, what `fuseloc run` and `fuseloc map triangulate` build by default. Matches are
#: verified against the known poses, so two-view tracks are trustworthy, and a sparse database
#: (the city's) needs them: on the tiny city COLMAP's defaults (`TriangulationConfig()`: no
#: two-view tracks, 15 inliers per pair) kept 208 points, these 1605.
MAP_TRIANGULATION = TriangulationConfig(ignore_two_view_tracks=False, min_inliers=8)


@dataclass(frozen=True)
class MapPaths:
    """Files of one map run (see module doc)."""

    root: Path

    @property
    def features(self) -> Path:
        return self.root / "features"

    @property
    def pairs(self) -> Path:
        return self.root / "pairs.txt"

    @property
    def database(self) -> Path:
        return self.root / "database.db"

    @property
    def model(self) -> Path:
        return self.root / "model"

    @property
    def info(self) -> Path:
        return self.root / "map.json"

    @property
    def complete(self) -> bool:
        """Whether the run finished: its model and map.json are written (the model last but one)."""
        return self.info.is_file() and (self.model / "points3D.bin").is_file()


def run_name(feature_config: FeatureConfig, matcher_config) -> str:
    """Provenance folder name, e.g. `map-sift-k1024-r800-mnn`."""
    return f"map-{feature_config.tag}-{getattr(matcher_config, 'tag', matcher_config.name)}"


def resize_factor(feature_config: FeatureConfig, reconstruction: pycolmap.Reconstruction) -> float:
    """Original pixels per detector pixel: the largest over the model's cameras (1 at full size)."""
    if not feature_config.resize_max:
        return 1.0
    sides = [max(c.width, c.height) for c in reconstruction.cameras.values()]
    return max([1.0] + [s / feature_config.resize_max for s in sides])


# -- verification against known poses -------------------------------------------------------

def relative_pose(cam0_from_world: pycolmap.Rigid3d, cam1_from_world: pycolmap.Rigid3d) -> pycolmap.Rigid3d:
    """cam1_from_cam0."""
    return cam1_from_world * cam0_from_world.inverse()


def essential_matrix(cam1_from_cam0: pycolmap.Rigid3d) -> np.ndarray:
    """E `[3 x 3]` with x1^T E x0 = 0 for normalized coordinates; zero for a zero baseline."""
    t = np.asarray(cam1_from_cam0.translation, dtype=np.float64)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ cam1_from_cam0.rotation.matrix()


def sampson_errors_px(points0: np.ndarray, points1: np.ndarray, camera0: pycolmap.Camera,
                      camera1: pycolmap.Camera, cam1_from_cam0: pycolmap.Rigid3d) -> np.ndarray:
    """Sampson distance `[M]` of correspondences `[M x 2]` (pixels) to the epipolar geometry of a
    known relative pose, in pixels. Computed on undistorted normalized coordinates (any camera
    model) and scaled by the mean focal length. Infinite for a zero baseline (no epipolar
    constraint exists: such a pair cannot triangulate anything)."""
    m = len(points0)
    t = np.asarray(cam1_from_cam0.translation)
    if m == 0:
        return np.zeros(0)
    if np.linalg.norm(t) < 1e-12:
        return np.full(m, np.inf)
    E = essential_matrix(cam1_from_cam0) / np.linalg.norm(t)  # Sampson is scale-free; keep it well conditioned
    x0 = np.c_[camera0.cam_from_img(np.asarray(points0, np.float64)), np.ones(m)]
    x1 = np.c_[camera1.cam_from_img(np.asarray(points1, np.float64)), np.ones(m)]
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.sum(x1 * Ex0, axis=1) ** 2
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.sqrt(num / den)
    err = np.where(np.isfinite(err), err, np.inf)
    focal = 0.5 * (camera0.mean_focal_length() + camera1.mean_focal_length())
    return err * focal


def verify_matches(features0: LocalFeatures, features1: LocalFeatures, matches: np.ndarray,
                   image0: pycolmap.Image, image1: pycolmap.Image, max_error_px: float) -> np.ndarray:
    """The rows of `matches` `[M x 2]` whose Sampson error under the known poses is below
    `max_error_px` (original pixels). Returns `[K x 2]` int64."""
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    rel = relative_pose(image0.cam_from_world(), image1.cam_from_world())
    err = sampson_errors_px(features0.keypoints[matches[:, 0]], features1.keypoints[matches[:, 1]],
                            image0.camera, image1.camera, rel)
    return matches[err < max_error_px]


# -- COLMAP database -------------------------------------------------------------------------

def _create_database(path: Path, reconstruction: pycolmap.Reconstruction) -> pycolmap.Database:
    """A fresh database with the model's cameras, rigs, images and frames under the model's ids,
    so triangulate_points finds each image's keypoints under the same image id and name."""
    path.unlink(missing_ok=True)
    db = pycolmap.Database.open(path)
    for camera in reconstruction.cameras.values():
        db.write_camera(camera, use_camera_id=True)
    for rig in reconstruction.rigs.values():
        db.write_rig(rig, use_rig_id=True)
    for image in reconstruction.images.values():
        # the frame is written after its images: the database checks the image is a frame member
        db.write_image(pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
                       use_image_id=True)
    for frame in reconstruction.frames.values():
        db.write_frame(frame, use_frame_id=True)
    return db


def calibrated_two_view_geometry(image0: pycolmap.Image, image1: pycolmap.Image,
                                 inliers: np.ndarray) -> pycolmap.TwoViewGeometry:
    """COLMAP's verified geometry of a pair from the known poses: CALIBRATED, cam2_from_cam1
    and E from the poses, `inliers` `[M x 2]` (keypoint rows of image0, image1) as uint32."""
    rel = relative_pose(image0.cam_from_world(), image1.cam_from_world())
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    geometry.cam2_from_cam1 = rel
    geometry.E = essential_matrix(rel)
    geometry.inlier_matches = np.ascontiguousarray(inliers, dtype=np.uint32)
    return geometry


def _write_pair(db: pycolmap.Database, image0: pycolmap.Image, image1: pycolmap.Image,
                matches: np.ndarray, inliers: np.ndarray) -> None:
    if image0.image_id > image1.image_id:  # COLMAP stores pairs with id0 < id1
        image0, image1 = image1, image0
        matches, inliers = matches[:, ::-1], inliers[:, ::-1]
    db.write_matches(image0.image_id, image1.image_id, np.ascontiguousarray(matches, dtype=np.uint32))
    db.write_two_view_geometry(image0.image_id, image1.image_id, calibrated_two_view_geometry(image0, image1, inliers))


# -- triangulation ---------------------------------------------------------------------------

def _pipeline_options(config: TriangulationConfig, scale: float) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.min_num_matches = config.min_inliers
    tri = options.triangulation
    tri.min_angle = config.min_tri_angle_deg
    tri.merge_max_reproj_error = config.merge_max_reproj_error * scale
    tri.complete_max_reproj_error = config.complete_max_reproj_error * scale
    tri.ignore_two_view_tracks = config.ignore_two_view_tracks
    options.mapper.filter_max_reproj_error = config.filter_max_reproj_error * scale
    options.mapper.filter_min_tri_angle = config.min_tri_angle_deg
    return options


def filter_points(reconstruction: pycolmap.Reconstruction, max_reproj_error_px: float | None,
                  min_tri_angle_deg: float, min_track_length: int) -> int:
    """In place: drop observations reprojecting worse than `max_reproj_error_px` (None: keep
    them), then points with a triangulation angle below `min_tri_angle_deg` or fewer than
    `min_track_length` observations. Returns the number of points removed."""
    before = reconstruction.num_points3D()
    manager = pycolmap.ObservationManager(reconstruction)
    if max_reproj_error_px is not None:
        manager.filter_points3D_with_large_reprojection_error(max_reproj_error_px, set(reconstruction.point3D_ids()))
    manager.filter_points3D_with_small_triangulation_angle(min_tri_angle_deg, set(reconstruction.point3D_ids()))
    manager.filter_points3D_with_short_tracks(min_track_length)
    reconstruction.update_point_3d_errors()
    return before - reconstruction.num_points3D()


def _unique_pairs(pairs) -> list[tuple[str, str]]:
    """Pairs in order, duplicates (either order) dropped; a self-pair is an error."""
    seen, out = set(), []
    for name0, name1 in pairs:
        if name0 == name1:
            raise FuseLocError(f"image paired with itself: {name0!r}")
        if frozenset((name0, name1)) not in seen:
            seen.add(frozenset((name0, name1)))
            out.append((name0, name1))
    return out


def _load_reference(reference_model) -> pycolmap.Reconstruction:
    from ..storage.colmap import read_model

    if isinstance(reference_model, pycolmap.Reconstruction):
        return pycolmap.Reconstruction(reference_model)
    return read_model(reference_model)


# -- the stages ------------------------------------------------------------------------------

@dataclass
class MapPlan:
    """What `plan_map` prepared for the stages: the checked reference (posed images, its points
    dropped), the image names (sorted), the pairs (written to `paths.pairs`) and the settings.

    feature_dir: the features folder `extract_features` writes into (the store is its
    `{feature.tag}` subfolder, `feature_root`)."""

    paths: MapPaths
    images_root: Path
    reference: pycolmap.Reconstruction
    names: list[str]
    pairs: list[tuple[str, str]]
    feature_config: FeatureConfig
    matcher_config: object
    config: TriangulationConfig
    feature_dir: Path
    t_start: float

    @cached_property
    def images(self) -> dict[str, pycolmap.Image]:
        return {im.name: im for im in self.reference.images.values()}

    @property
    def feature_root(self) -> Path:
        from .features.extract import feature_store_path

        return feature_store_path(self.feature_dir, self.feature_config)

    @property
    def scale(self) -> float:
        return resize_factor(self.feature_config, self.reference)

    @property
    def max_epipolar_px(self) -> float:
        """The verification threshold in original pixels (the model's unit)."""
        return self.config.max_epipolar_error * self.scale


def plan_map(images_root: str | Path, reference_model, feature_config: FeatureConfig, matcher_config,
             out_dir: str | Path, pairs=None, config: TriangulationConfig = TriangulationConfig(),
             feature_dir: str | Path | None = None) -> MapPlan:
    """Stage 0: check the reference, choose the pairs and write them to the run's `pairs.txt`
    (arguments as `triangulate_map`'s)."""
    from ..storage.pairs import read_pairs, write_pairs

    t_start = time.perf_counter()
    images_root = Path(images_root)
    reference = _load_reference(reference_model)
    unposed = [im.name for im in reference.images.values() if not im.has_pose]
    if unposed:
        raise FuseLocError(f"reference model has {len(unposed)} images without a pose (e.g. {unposed[0]!r}); "
                           "triangulation needs known poses")
    if reference.num_images() < 2:
        raise FuseLocError(f"reference model has {reference.num_images()} images; need at least 2")
    # the output keeps the poses and intrinsics, never the reference's points or observations
    reference.delete_all_points2D_and_points3D()
    images = {im.name: im for im in reference.images.values()}

    paths = MapPaths(Path(out_dir) / run_name(feature_config, matcher_config))
    paths.root.mkdir(parents=True, exist_ok=True)
    if pairs is None:
        pair_list = pairs_from_covisibility(reference)
    elif isinstance(pairs, (str, Path)):
        pair_list = read_pairs(pairs, known_names=images)
    else:
        pair_list = _unique_pairs(pairs)
        unknown = sorted({n for p in pair_list for n in p} - images.keys())
        if unknown:
            raise FuseLocError(f"{len(unknown)} paired images are not in the reference model, e.g. {unknown[0]!r}")
    write_pairs(pair_list, paths.pairs)
    logger.info("map %s: %d images from %s, %d pairs", paths.root, len(images), images_root, len(pair_list))
    return MapPlan(paths=paths, images_root=images_root, reference=reference, names=sorted(images),
                   pairs=pair_list, feature_config=feature_config, matcher_config=matcher_config, config=config,
                   feature_dir=Path(feature_dir) if feature_dir is not None else paths.features, t_start=t_start)


def extract_map_features(plan: MapPlan, names: list[str] | None = None, overwrite: bool = False) -> Path:
    """Stage 1: local features of `names` (default: every image of the map) into the map's
    FeatureStore; images already there are skipped unless `overwrite`. Returns the store folder."""
    from .features.extract import extract_features

    return extract_features(plan.images_root, plan.names if names is None else names, plan.feature_config,
                            plan.feature_dir, overwrite=overwrite)


@dataclass(frozen=True)
class PairMatches:
    """One pair's 2D-2D matches `[M x 2]` and the rows of them verified against the known poses
    `[K x 2]` (int64 keypoint indices into image0's and image1's stored features)."""

    name0: str
    name1: str
    matches: np.ndarray
    inliers: np.ndarray


def match_and_verify(plan: MapPlan, pairs: list[tuple[str, str]] | None = None, matcher=None,
                     progress: bool = True) -> Iterator[PairMatches]:
    """Stage 2: match each pair (default: the plan's) with the stored features and verify the
    matches against the known poses; yields PairMatches in pair order. `matcher`: a built
    matcher to reuse (default: built here from the plan's configuration)."""
    from ..storage.feature_store import FeatureStore
    from .matchers import get_matcher

    pairs = plan.pairs if pairs is None else pairs
    matcher = matcher if matcher is not None else get_matcher(plan.matcher_config)
    images, max_px = plan.images, plan.max_epipolar_px
    # Descriptors of a large map do not fit in memory: a small cache of features for matching
    # (pairs come grouped by their first image).
    features = lru_cache(maxsize=_FEATURE_CACHE)(FeatureStore(plan.feature_root).get)
    for name0, name1 in tqdm(pairs, desc=f"match ({plan.matcher_config.name}) + verify", unit="pair",
                             disable=not progress):
        f0, f1 = features(name0), features(name1)
        matches = np.asarray(matcher.match(f0, f1), dtype=np.int64).reshape(-1, 2)
        inliers = verify_matches(f0, f1, matches, images[name0], images[name1], max_px)
        yield PairMatches(name0, name1, matches, inliers)


def write_database(plan: MapPlan, verified: Iterable[PairMatches]) -> dict:
    """Stage 3: a fresh COLMAP database (`paths.database`) with the model's cameras and images,
    every image's stored keypoints, and each pair's matches and verified geometry, in the order
    given. Returns the match counts (pairs, matches, verified_matches, pairs_used)."""
    from ..storage.feature_store import FeatureStore

    store = FeatureStore(plan.feature_root)
    images = plan.images
    db = _create_database(plan.paths.database, plan.reference)
    counts = {"pairs": 0, "matches": 0, "verified_matches": 0, "pairs_used": 0}
    try:
        for name in tqdm(plan.names, desc="keypoints -> database", unit="image", disable=len(plan.names) < 2):
            db.write_keypoints(images[name].image_id, np.ascontiguousarray(store.get(name).keypoints, dtype=np.float32))
        for pair in verified:
            counts["pairs"] += 1
            counts["matches"] += len(pair.matches)
            counts["verified_matches"] += len(pair.inliers)
            counts["pairs_used"] += len(pair.inliers) >= plan.config.min_inliers
            _write_pair(db, images[pair.name0], images[pair.name1], pair.matches, pair.inliers)
    finally:
        db.close()
    if counts["pairs"] != len(plan.pairs):
        raise FuseLocError(f"{plan.paths.database}: {counts['pairs']} pairs written, the plan has {len(plan.pairs)}")
    logger.info("%d pairs: %d matches, %d verified (%.0f%%) at %.1f px; %d pairs with >= %d inliers",
                counts["pairs"], counts["matches"], counts["verified_matches"],
                100 * counts["verified_matches"] / max(counts["matches"], 1), plan.max_epipolar_px,
                counts["pairs_used"], plan.config.min_inliers)
    return counts


def triangulate_database(plan: MapPlan, counts: dict) -> Path:
    """Stage 4: COLMAP's point triangulator over the database with the poses fixed, the final
    filter, the keypoint invariant checked, the model written atomically and `map.json` beside
    it (`counts`: `write_database`'s). Returns the model folder."""
    from ..storage.colmap import model_stats, write_model
    from ..storage.feature_store import FeatureStore

    paths, config, scale = plan.paths, plan.config, plan.scale
    tmp_model = paths.root / "model.tmp"
    shutil.rmtree(tmp_model, ignore_errors=True)
    tmp_model.mkdir()
    t_tri = time.perf_counter()
    rec = pycolmap.triangulate_points(plan.reference, paths.database, plan.images_root, tmp_model, clear_points=True,
                                      options=_pipeline_options(config, scale), refine_intrinsics=False)
    logger.info("triangulated %d points in %.1f s", rec.num_points3D(), time.perf_counter() - t_tri)
    removed = filter_points(rec, None if config.final_max_reproj_error is None else config.final_max_reproj_error * scale,
                            config.min_tri_angle_deg, config.min_track_length)
    if removed:
        logger.info("final filter removed %d points", removed)
    _check_observations_are_keypoints(rec, FeatureStore(plan.feature_root))

    shutil.rmtree(tmp_model)
    tmp_model.mkdir()
    write_model(rec, tmp_model)
    shutil.rmtree(paths.model, ignore_errors=True)
    tmp_model.replace(paths.model)  # a reader never sees a half-written model

    stats = model_stats(rec)
    matcher = plan.matcher_config
    info = {
        "feature": asdict(plan.feature_config),
        "matcher": asdict(matcher) if hasattr(matcher, "__dataclass_fields__") else str(matcher),
        "triangulation": asdict(config),
        "resize_factor": scale,
        "features": str(plan.feature_root.resolve()),
        "pairs": counts["pairs"],
        "matches": counts["matches"],
        "verified_matches": counts["verified_matches"],
        "stats": stats,
        "seconds": round(time.perf_counter() - plan.t_start, 2),
    }
    paths.info.write_text(json.dumps(info, indent=2, default=str))
    logger.info("model %s: %s", paths.model, stats)
    return paths.model


def triangulate_map(images_root: str | Path, reference_model, feature_config: FeatureConfig, matcher_config,
                    out_dir: str | Path, pairs=None, config: TriangulationConfig = TriangulationConfig(),
                    feature_dir: str | Path | None = None, overwrite_features: bool = False) -> Path:
    """Triangulate 3D points for a model of known poses, in this process. Returns the written
    model folder. (`jobs.map_geometry.triangulate_map_on_ray` runs stages 1 and 2 on Ray.)

    images_root: folder the model's image names are relative to.
    reference_model: COLMAP model folder (or a pycolmap.Reconstruction) with the posed images;
        its points, if any, are discarded.
    feature_config / matcher_config: the local features (their keypoints become the model's
        points2D) and how pairs are matched (`fuseloc.pipeline.matchers.MatcherConfig`).
    out_dir: parent folder; the run goes to `out_dir/map-{feature.tag}-{matcher}/` (MapPaths).
    pairs: None (from pose covisibility), a pair-file path, or a list of (name0, name1).
    feature_dir: a shared features folder to use instead of the run's `features/` (the store
        is its `{feature.tag}` subfolder, as `extract_features` lays it out).
    """
    clock = StageClock()
    with clock("plan"):
        plan = plan_map(images_root, reference_model, feature_config, matcher_config, out_dir, pairs, config,
                        feature_dir)
    return triangulate_plan(plan, overwrite_features, clock)


def triangulate_plan(plan: MapPlan, overwrite_features: bool = False, clock: StageClock | None = None) -> Path:
    """Stages 1-4 of a plan in this process; map.json records each stage's wall and CPU seconds
    (`clock`'s earlier stages included). Returns the model folder."""
    clock = clock or StageClock()
    with clock("extract"):
        extract_map_features(plan, overwrite=overwrite_features)
    with clock("match+database"):  # one pass: each pair is written as soon as it is verified
        counts = write_database(plan, match_and_verify(plan))
    with clock("triangulate"):
        model = triangulate_database(plan, counts)
    update_map_info(plan.paths, stages=clock.record())
    return model


class StageClock:
    """Wall and CPU seconds of this process per named stage:

        clock = StageClock()
        with clock("extract") as lap: ...      # lap.wall, lap.cpu once the block is left
        clock.record()                         # {"extract": {"wall_s": 1.2, "cpu_s": 1.1}, ...}
    """

    @dataclass
    class Lap:
        wall: float = 0.0
        cpu: float = 0.0
        extra_cpu: float = 0.0  # CPU seconds spent elsewhere for this stage (e.g. Ray workers)

    def __init__(self):
        self.laps: dict[str, StageClock.Lap] = {}

    @contextmanager
    def __call__(self, name: str):
        lap = self.laps[name] = StageClock.Lap()
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield lap
        finally:
            lap.wall, lap.cpu = time.perf_counter() - wall, time.process_time() - cpu

    def record(self) -> dict[str, dict[str, float]]:
        return {name: {"wall_s": round(lap.wall, 2), "cpu_s": round(lap.cpu + lap.extra_cpu, 2)}
                for name, lap in self.laps.items()}


def update_map_info(paths: MapPaths, **fields) -> Path:
    """Add `fields` to the run's map.json (written by `triangulate_database`)."""
    from ..storage.atomic import write_text_atomic

    info = json.loads(paths.info.read_text())
    info.update(fields)
    return write_text_atomic(paths.info, json.dumps(info, indent=2, default=str))


def _check_observations_are_keypoints(rec: pycolmap.Reconstruction, store) -> None:
    """Guard the invariant the codebook relies on: points2D are the stored keypoints, in order."""
    for image in rec.images.values():
        kp = store.get(image.name).keypoints
        xy = np.array([p.xy for p in image.points2D]).reshape(-1, 2)
        if xy.shape != kp.shape or (len(kp) and np.abs(xy - kp).max() > 1e-3):
            raise FuseLocError(f"triangulated image {image.name!r}: points2D do not match the stored keypoints")
