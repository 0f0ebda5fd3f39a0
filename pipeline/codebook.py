"""The in-memory reference codebook builder (FUSELOC, paper Eq. 1-2).

Each 3D point i of an SfM model gets the mean of its fused appearance descriptors
`d_ij = lambda * local_ij + (1 - lambda) * trunc(global_j)` over its track. This module is the
ground truth for the distributed (Ray/Zarr) builder: it keeps everything in memory and is meant
to be obviously right, not fast. `iter_fused_observations` is the part both builders share.

    >>> codebook = build_codebook_from(reconstruction, feature_store, globals_by_name,
    ...                                FusionConfig(lambda_=0.5))             # doctest: +SKIP
    >>> fused_query = codebook_fuser(codebook)(query_local, query_global)          # doctest: +SKIP
"""
from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from ..core.codebook import CODEBOOK_FORMAT, CODEBOOK_VERSION, Codebook, CodebookError
from ..core.configs import config_from_dict, config_to_dict
from ..core.errors import FuseLocError, ShapeError
from ..core.features import FeatureConfig, LocalFeatures
from ..core.shapes import check_finite, check_shape
from .fusion import Fuser, FusionConfig, Truncation, effective_global_weight, make_truncation
from .global_features.base import GlobalConfig

logger = logging.getLogger(__name__)

class FeatureSource(Protocol):
    """Local features by database image name (e.g. `storage.feature_store.FeatureStore`)."""

    def get(self, name: str) -> LocalFeatures: ...


# ----------------------------------------------------------------------------- the contract


def codebook_meta(fusion: FusionConfig, truncation_state: Mapping[str, np.ndarray], feature: FeatureConfig | None,
                  global_: GlobalConfig | None, *, model: str | Path | None = None,
                  feature_store: str | Path | None = None, num_observations: int = 0, **extra) -> dict:
    """The `meta` of every codebook, whoever builds it (reference builder, Ray build, update).

    It records what a consumer needs to rebuild the query side from the codebook alone: the
    fusion, the truncation, the local feature and global descriptor configurations (the fitted
    global state travels beside it as arrays), and where the map's COLMAP model (covisibility
    vote) and database features (hloc) are. `extra` adds job-specific records (`build`,
    `update`, `source`). A feature or global config of None records only what is known (a
    codebook built from precomputed descriptors); the query encoder then asks for them.
    """
    tstate = {k: np.asarray(v) for k, v in truncation_state.items()}
    local = {} if feature is None else {"name": feature.name, "tag": feature.tag, "config": config_to_dict(feature)}
    if model is not None:
        local["model"] = str(Path(model).resolve()) if "://" not in str(model) else str(model)
    if feature_store is not None:
        local["store"] = str(Path(feature_store).resolve())
    global_meta = {} if global_ is None else {"name": global_.name, "config": config_to_dict(global_)}
    meta = {
        "format": CODEBOOK_FORMAT,
        "version": CODEBOOK_VERSION,
        "fusion": fusion.to_dict(),
        "fusion_tag": fusion.tag,
        # how much the global part counts against the local one (docs/ablation.md)
        "effective_global_weight": effective_global_weight(fusion, int(tstate["in_dim"]), int(tstate["out_dim"])),
        "truncation": {"name": str(tstate["name"]), "in_dim": int(tstate["in_dim"]), "out_dim": int(tstate["out_dim"])},
        "local_features": local,
        "global_descriptor": global_meta,
        "num_observations": int(num_observations),
        **extra,
    }
    return json.loads(json.dumps(meta))  # exactly what a reader gets back (tuples become lists)


def codebook_fuser(codebook: Codebook) -> Fuser:
    """The exact transform the map was built with (its FusionConfig and fitted truncation)."""
    return Fuser(FusionConfig.from_dict(codebook.meta["fusion"]), Truncation.from_state(codebook.truncation_state))


def recorded_feature_config(codebook: Codebook) -> FeatureConfig | None:
    """The FeatureConfig the map's local features were extracted with (None if unrecorded):
    queries must be extracted the same way."""
    config = (codebook.meta.get("local_features") or {}).get("config")
    return None if config is None else config_from_dict(FeatureConfig, config)


def recorded_global_config(codebook: Codebook) -> GlobalConfig | None:
    """The GlobalConfig of the map's global descriptor (None if unrecorded); its fitted state
    is `codebook.global_state`."""
    config = (codebook.meta.get("global_descriptor") or {}).get("config")
    return None if config is None else config_from_dict(GlobalConfig, config)


# ----------------------------------------------------------------------------- observations


@dataclass
class ObservationBlock:
    """Fused observations: row k is point `point_ids[k]` seen in image `image_ids[k]`.

    point_ids `[B]` int64, image_ids `[B]` int64 (pycolmap ids), descriptors `[B x D]` float32.
    """

    point_ids: np.ndarray
    image_ids: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.point_ids)


@dataclass
class ImageObservations:
    """What one database image observes: point3D ids `[K]` int64, point2D indices `[K]` int64
    (rows of the image's local features) and the model's 2D positions `[K x 2]` float64."""

    point_ids: np.ndarray
    point2D_idxs: np.ndarray
    xy: np.ndarray


def observations_by_image(reconstruction) -> dict[int, ImageObservations]:
    """image_id -> its observations, in image-id order (images observing nothing are left out).

    Read per image (pycolmap keeps tracks and images' 2D points consistent), which is ~2x faster
    than walking every track element. Raises CodebookError for an empty map or a point without
    observations.
    """
    if reconstruction.num_points3D() == 0:
        raise CodebookError("the reconstruction has no 3D points: nothing to build a codebook from")
    per_image = {}
    for image_id in sorted(reconstruction.images.keys()):
        image = reconstruction.image(image_id)
        idxs = np.asarray(image.get_observation_point2D_idxs(), dtype=np.int64)
        if len(idxs):
            points2D = image.get_observation_points2D()  # same order as the indices
            per_image[image_id] = ImageObservations(
                point_ids=np.array([p.point3D_id for p in points2D], dtype=np.int64),
                point2D_idxs=idxs,
                xy=np.array([p.xy for p in points2D], dtype=np.float64).reshape(-1, 2),
            )
    observed = np.concatenate([o.point_ids for o in per_image.values()]) if per_image else np.zeros(0, np.int64)
    lonely = np.setdiff1d(np.fromiter(reconstruction.point3D_ids(), dtype=np.int64), observed)
    if len(lonely):
        raise CodebookError(
            f"3D point {lonely[0]} has no observations (empty track; {len(lonely)} such points)"
        )
    return per_image


def _check_features(name: str, features: LocalFeatures, obs: ImageObservations, dim: int, tol: float | None):
    """The features are the ones the model's tracks index (count, dimension, keypoint positions)."""
    if features.dim != dim:
        raise ShapeError(
            f"image {name}: local descriptors have dimension {features.dim}, the truncation "
            f"produces {dim} (all database images need the same local feature)"
        )
    idxs = obs.point2D_idxs
    if idxs.max() >= len(features):
        raise CodebookError(
            f"image {name}: the model observes keypoint {idxs.max()} but the features have "
            f"only {len(features)}: features and model do not match"
        )
    if tol is None:
        return
    err = np.abs(obs.xy - features.keypoints[idxs]).max(axis=1)
    if err.max() > tol:
        worst = int(err.argmax())
        raise CodebookError(
            f"image {name}: keypoint {idxs[worst]} is at {obs.xy[worst].round(2).tolist()} in the model "
            f"but at {features.keypoints[idxs[worst]].round(2).tolist()} in the features (> {tol} px): "
            "features and model do not match (or use another pixel convention)"
        )


def iter_fused_observations(
    reconstruction,
    features: FeatureSource | Mapping[str, LocalFeatures],
    global_descs: Mapping[str, np.ndarray],
    fuser: Fuser,
    block_size: int = 65536,
    keypoint_tolerance_px: float | None = 0.25,
    progress: bool = False,
    observations: dict[int, ImageObservations] | None = None,
) -> Iterator[ObservationBlock]:
    """Fused appearance descriptors of every observation, in blocks of at most `block_size` rows.

    Images are visited in pycolmap image-id order and their features loaded once each; a block
    may span images. features: name -> LocalFeatures (point2D_idx indexes its rows);
    global_descs: name -> untruncated `[G]`. `keypoint_tolerance_px`: maximum disagreement
    between the model's 2D points and the features' keypoints (None: do not check).
    `observations`: `observations_by_image(reconstruction)` where the caller already has it.
    """
    if block_size < 1:
        raise FuseLocError(f"block_size must be positive, got {block_size}")
    if observations is None:
        observations = observations_by_image(reconstruction)
    buf: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    buffered = 0
    for image_id, obs in tqdm(observations.items(), desc="fuse", unit="image", disable=not progress):
        name = reconstruction.image(image_id).name
        local = _features_of(features, name)
        _check_features(name, local, obs, fuser.truncation.out_dim, keypoint_tolerance_px)
        fused = fuser(local.descriptors[obs.point2D_idxs], _global_of(global_descs, name))
        buf.append((obs.point_ids, np.full(len(obs.point_ids), image_id, np.int64), fused))
        buffered += len(obs.point_ids)
        while buffered >= block_size:
            block, buf = _split_block(buf, block_size)
            buffered -= block_size
            yield block
    if buffered:
        yield _split_block(buf, buffered)[0]


def _split_block(buf, n):
    """First n rows of the buffered arrays as a block, and the rest as the new buffer."""
    cat = [np.concatenate(parts) for parts in zip(*buf)]
    block = ObservationBlock(*(a[:n] for a in cat))
    rest = [tuple(a[n:] for a in cat)] if len(cat[0]) > n else []
    return block, rest


def _features_of(features, name: str) -> LocalFeatures:
    local = features.get(name)  # a FeatureStore raises its own MissingFeaturesError; a dict gives None
    if local is None:
        raise CodebookError(f"no local features for database image {name}")
    return local


def _global_of(global_descs: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    if name not in global_descs:
        raise CodebookError(f"no global descriptor for database image {name}")
    g = np.asarray(global_descs[name], dtype=np.float32)
    check_shape(f"global descriptor of {name}", g, (None,))
    return check_finite(f"global descriptor of {name}", g)


# ----------------------------------------------------------------------------- builder


def build_codebook_from(
    reconstruction,
    features: FeatureSource | Mapping[str, LocalFeatures],
    global_descs: Mapping[str, np.ndarray],
    config: FusionConfig,
    truncation: Truncation | None = None,
    *,
    feature: FeatureConfig | None = None,
    global_: GlobalConfig | None = None,
    global_state: dict[str, np.ndarray] | None = None,
    model: str | Path | None = None,
    feature_store: str | Path | None = None,
    block_size: int = 65536,
    keypoint_tolerance_px: float | None = 0.25,
    progress: bool = True,
) -> Codebook:
    """The codebook of a pycolmap Reconstruction (reference builder, all in memory).

    features: database image name -> LocalFeatures (e.g. a FeatureStore); global_descs: name ->
    `[G]` float32 for every image of the model. `truncation`: a ready (fitted) one, else made
    from `config.truncation` for G -> D and, for pca, fitted on the model's database globals.
    feature / global_: the configurations the descriptors were extracted with, model /
    feature_store: where the map's model and database features are (all recorded in `meta`
    by `codebook_meta`, for the query side); global_state: the global extractor's fitted arrays
    (VLAD vocabulary...).
    """
    observations = observations_by_image(reconstruction)  # empty map / empty tracks fail here, early
    image_ids = sorted(reconstruction.images.keys())
    names = [reconstruction.image(i).name for i in image_ids]
    db_global = np.stack([_global_of(global_descs, n) for n in names]).astype(np.float32)
    first = reconstruction.image(next(iter(observations)))
    local_dim = _features_of(features, first.name).dim
    G = db_global.shape[1]

    if truncation is None:
        truncation = make_truncation(config.truncation, G, local_dim)
        truncation.fit(db_global)
    elif truncation.in_dim != G or truncation.out_dim != local_dim:
        raise ShapeError(
            f"truncation {truncation.name!r} maps {truncation.in_dim} -> {truncation.out_dim}, but the "
            f"global descriptors have {G} dimensions and the local descriptors {local_dim}"
        )
    fuser = Fuser(config, truncation)

    point_ids = np.array(sorted(reconstruction.point3D_ids()), dtype=np.int64)
    sums = np.zeros((len(point_ids), local_dim), np.float32)
    counts = np.zeros(len(point_ids), np.int64)
    for block in iter_fused_observations(reconstruction, features, global_descs, fuser, block_size,
                                         keypoint_tolerance_px, progress, observations):
        rows = np.searchsorted(point_ids, block.point_ids)
        np.add.at(sums, rows, block.descriptors)
        counts += np.bincount(rows, minlength=len(point_ids))
    track_lengths = np.array([reconstruction.point3D(int(p)).track.length() for p in point_ids])
    assert np.array_equal(counts, track_lengths), "every observation is visited exactly once"

    means = sums / counts[:, None].astype(np.float32)
    descriptors = means.astype(np.float16)
    if not np.all(np.isfinite(descriptors)):
        raise CodebookError("mean descriptors overflow float16 (are the local descriptors normalised?)")
    xyz = np.array([reconstruction.point3D(int(p)).xyz for p in point_ids], dtype=np.float64).reshape(-1, 3)
    meta = codebook_meta(config, truncation.state(), feature, global_, model=model, feature_store=feature_store,
                         num_observations=int(counts.sum()))
    logger.info("codebook: %d points, %d observations, %d database images, D=%d, G=%d, %s",
                len(point_ids), counts.sum(), len(names), local_dim, G, config.tag)
    return Codebook(
        point_ids=point_ids,
        xyz=xyz,
        descriptors=descriptors,
        sums=sums,
        counts=counts.astype(np.int32),
        db_image_names=np.array(names, dtype=str),
        db_global=db_global,
        truncation_state=truncation.state(),
        global_state={k: np.asarray(v) for k, v in (global_state or {}).items()},
        meta=meta,
    )


def build_codebook(
    model_path: str | Path,
    feature_dir: str | Path,
    global_descs_path: str | Path,
    fusion_config: FusionConfig,
    out_path: str | Path,
    **kwargs,
) -> Path:
    """hloc-style stage: COLMAP model + feature store + global descriptors -> codebook `.npz`.

    model_path: a COLMAP reconstruction folder (binary or text); feature_dir: a
    `storage.feature_store.FeatureStore` folder (its name is recorded as the features' tag);
    global_descs_path: an `.npz` read by `storage.codebook_file.read_global_descriptors`.
    kwargs go to `build_codebook_from`.
    Returns `out_path`.
    """
    from ..storage.codebook_file import read_global_descriptors, save_codebook
    from ..storage.colmap import read_model
    from ..storage.feature_store import FeatureStore

    reconstruction = read_model(model_path)
    store = FeatureStore(feature_dir)
    globals_ = read_global_descriptors(global_descs_path)
    recorded = globals_.meta.get("config")
    kwargs.setdefault("global_", None if recorded is None else config_from_dict(GlobalConfig, recorded))
    kwargs.setdefault("global_state", globals_.state)
    kwargs.setdefault("model", model_path)
    kwargs.setdefault("feature_store", feature_dir)
    codebook = build_codebook_from(reconstruction, store, globals_.as_dict(), fusion_config, **kwargs)
    return save_codebook(codebook, out_path)
