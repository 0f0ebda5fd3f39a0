"""City-scale map building on Ray: database images -> a published codebook version.

    version = build_map("maps/model", "data/images", "stores/city", BuildConfig(...))
    fuseloc map build maps/model --images data/images --store stores/city --feature sift ...

The job, stage by stage (each stage function is usable on its own):

1. `plan_image_build` (driver): reads the COLMAP model, fits what is fitted on the database
   (the global model, e.g. the VLAD vocabulary, on `fit_sample_images` images, and a fitted
   truncation, e.g. the default's pcaw, on `truncation_fit_images`), spread evenly over the
   image ids (stored with the version; with samples covering every image the result is the
   reference builder's), and writes to the spill folder: the
   shard inputs (the images of each shard with their observations as dense point indices; every
   database image is in a shard, also those observing nothing, because the heavy variant needs
   every image's global descriptor) and the point table of each range (ids, xyz, track lengths).
2. `run_image_shards`: a Ray Data pipeline over the shard ids, `map_batches` on an actor pool
   (`ActorPoolStrategy`) whose actors hold the local and global networks (loaded once per actor,
   CPU or GPU by config; features from a FeatureStore are reused). Each shard's observations are
   fused with THE `fuse`, pre-aggregated into per-point partial sums and counts, and spilled as
   one Arrow file per point range (range = dense index // chunk_points); then the shard's
   marker. The streaming executor keeps at most `actors_max * max_shards_per_actor` shards in
   flight (backpressure), so no process ever holds all observations.
3. The driver gathers the database global descriptors `[M x G]` from the shards (heavy variant)
   and stages a version in the store (`CodebookStore.begin`).
4. `run_reduce` (reduce.py): Ray tasks own disjoint chunk-aligned ranges, sum only their
   ranges' partial files and `write_range` them; then `publish`.

Memory stays bounded however large the map: shards stream, a reducer holds one range, the
driver holds the model (its input) and `[M x G]` global descriptors. A re-run with the same
spill folder resumes: shards with a marker and ranges the staged version has are skipped.
`build_from_observations` runs steps 2-4 on any `ObservationSource` (e.g. synthetic
observations for benchmarks), sharing the spill and reduce code.
"""
from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from ..core.codebook import CODEBOOK_FORMAT, CODEBOOK_VERSION, CodebookError
from ..core.errors import ConfigError, FuseLocError
from ..pipeline.codebook import codebook_meta
from .build.config import BuildConfig
from .build.reduce import run_reduce
from .build.rows import raise_row_error, shard_rows
from .build.spill import SpillDir, spill_partials
from .build.synthetic import ObservationSource

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)

def default_spill_dir(store_url: str | Path) -> Path:
    """`<store>.spill` beside a local store (URL stores need an explicit spill folder)."""
    text = str(store_url)
    if "://" in text and not text.startswith("file://"):
        raise ConfigError(f"store {text!r} is not a local folder: give a spill folder (--spill-dir) on local disk")
    path = Path(text.removeprefix("file://")).absolute()
    return path.with_name(path.name + ".spill")


def _ranges(num_points: int, chunk_points: int) -> list[tuple[int, int, int]]:
    """(range k, start, stop) of the dense point index, chunk-aligned as the store chunks it."""
    return [(k, s, min(s + chunk_points, num_points)) for k, s in enumerate(range(0, num_points, chunk_points))]


def write_point_tables(spill: SpillDir, num_points: int, chunk_points: int,
                       points: Callable[[int, int], tuple[np.ndarray, np.ndarray]],
                       expected_counts: Callable[[int, int], np.ndarray | None]) -> int:
    """Write each range's point table (skipping those present); returns how many were written."""
    written = 0
    for k, start, stop in _ranges(num_points, chunk_points):
        if not spill.points(k).is_file():
            ids, xyz = points(start, stop)
            spill.save_points(k, ids, xyz, expected_counts(start, stop))
            written += 1
    return written


# ----------------------------------------------------------------------------- map stage (Ray Data)


def _map_shards(todo: Sequence[int], fn, *, desc: str, progress: bool, worker_retries: int, **map_kwargs) -> dict:
    """Stream the shard ids through `map_batches(fn, **map_kwargs)`; sums the stats rows.

    Fault tolerance: Ray Data re-runs the task of a worker that died and restarts a dead map
    actor (its defaults; the retry bound is the shard's attempt count, `SpillDir.start_attempt`,
    which `fn` checks); an actor that dies while loading its networks is replaced at most
    `worker_retries` times in a row (DataContext.max_consecutive_actor_init_deaths)."""
    import ray

    totals = {"shards": 0, "skipped_shards": 0, "images": 0, "observations": 0}
    if not todo:
        return {**totals, "seconds": 0.0}
    context = ray.data.DataContext.get_current()
    changes = {"enable_progress_bars": False}  # ours below is per shard
    if hasattr(context, "max_consecutive_actor_init_deaths"):  # Ray >= 2.61
        changes["max_consecutive_actor_init_deaths"] = worker_retries
    saved = {key: getattr(context, key) for key in changes}
    for key, value in changes.items():
        setattr(context, key, value)
    try:
        ds = ray.data.from_items([{"shard": int(s)} for s in todo], override_num_blocks=len(todo))
        ds = ds.map_batches(fn, batch_size=1, **map_kwargs)
        t0 = time.perf_counter()
        with tqdm(total=len(todo), desc=desc, unit="shard", disable=not progress) as bar:
            for row in ds.iter_rows():
                raise_row_error(row)
                totals["shards"] += 1
                totals["skipped_shards"] += int(row["skipped"])
                totals["images"] += int(row.get("images", 0))
                totals["observations"] += int(row["observations"])
                for key, value in row.items():
                    if key.startswith("seconds_"):
                        totals[key] = totals.get(key, 0.0) + float(value)
                bar.update(1)
    finally:
        for key, value in saved.items():
            setattr(context, key, value)
    totals["seconds"] = seconds = time.perf_counter() - t0
    logger.info("%s: %d shards, %d images (%.2f images/s), %d observations (%.0f observations/s) in %.1f s",
                desc, totals["shards"], totals["images"], totals["images"] / max(seconds, 1e-9),
                totals["observations"], totals["observations"] / max(seconds, 1e-9), seconds)
    stages = {k[len("seconds_"):]: round(v, 2) for k, v in totals.items() if k.startswith("seconds_")}
    if stages:
        logger.info("%s: worker seconds per stage %s", desc, stages)
    return totals


def _observation_shards(batch: dict[str, np.ndarray], source: ObservationSource, spill_root: str,
                        chunk_points: int, worker_retries: int) -> dict[str, np.ndarray]:
    """Ray Data task body for observation sources: count the attempt, generate, pre-aggregate,
    spill, mark."""
    spill = SpillDir(spill_root)

    def encode(shard: int) -> dict:
        done = spill.shard_done(shard)
        if done is not None:
            return {"shard": shard, "observations": done["observations"], "skipped": True,
                    "seconds_generate": 0.0, "seconds_spill": 0.0}
        spill.start_attempt(shard, worker_retries)
        t0 = time.perf_counter()
        point_ids, descriptors = source.shard(shard)
        t1 = time.perf_counter()
        ranges = spill_partials(spill, shard, source.dense_index(point_ids), descriptors, chunk_points,
                                source.num_points)
        spill.mark_shard_done(shard, observations=len(point_ids), ranges=ranges)
        return {"shard": shard, "observations": len(point_ids), "skipped": False, "seconds_generate": t1 - t0,
                "seconds_spill": time.perf_counter() - t1}

    return shard_rows(batch["shard"], encode)


def run_observation_shards(source: ObservationSource, spill: SpillDir, config: BuildConfig,
                           shards: Sequence[int] | None = None, progress: bool = True) -> dict:
    """Map stage of an observation source: the shards without a marker (or `shards`), as Ray
    Data tasks (one CPU each; the streaming executor bounds how many run and wait)."""
    import ray

    wanted = range(source.num_shards) if shards is None else shards
    todo = [s for s in wanted if spill.shard_done(s) is None]
    spill.reset_attempts()
    stats = _map_shards(todo, _observation_shards, desc="observations", progress=progress,
                        worker_retries=config.worker_retries,
                        fn_kwargs={"source": source, "spill_root": str(spill.root), "chunk_points": config.chunk_points,
                                   "worker_retries": config.worker_retries},
                        compute=ray.data.TaskPoolStrategy(), num_cpus=1)
    stats["skipped_shards"] += len(wanted) - len(todo)
    return stats


# ----------------------------------------------------------------------------- stage + reduce + publish


def _reduce_and_publish(store_url: str, spill: SpillDir, record: dict, config: BuildConfig, begin: dict,
                        progress: bool) -> str:
    """Stage the version (or resume the staged one), reduce the missing ranges, publish."""
    from ..storage.codebook_store import CodebookStore, StagingNotFound

    store = CodebookStore(store_url)
    writer = None
    if record.get("staging_id"):
        try:
            writer = store.resume(record["staging_id"])
        except StagingNotFound:
            logger.warning("staged version %s is gone; staging a new one", record["staging_id"])
    if writer is None:
        writer = store.begin(chunk_points=config.chunk_points, **begin)
        record["staging_id"] = writer.staging_id
        spill.write_record(record)
    record["reduce"] = run_reduce(writer, store_url, spill, config.reduce_tasks, config.cpus_per_reducer, progress,
                                  max_retries=config.worker_retries)
    version = writer.publish()
    record["version"] = version
    spill.write_record(record)
    if not config.keep_spill:
        shutil.rmtree(spill.root, ignore_errors=True)
    return version


class StoreMismatchError(CodebookError):
    """The store's published versions hold another feature type or descriptor dimension."""


def check_store_compatible(store_url: str | Path, dim: int, feature: str | None) -> None:
    """Refuse to publish `dim`-D descriptors of local feature `feature` (None: unknown) into a
    store whose latest version has another dimension or feature type (queries would mix them)."""
    from ..storage.codebook_store import CodebookStore

    store = CodebookStore(store_url)
    latest = store.latest()
    if latest is None:
        return
    reader = store.open(latest)
    theirs = (reader.meta.get("local_features") or {}).get("name")
    if reader.dim != dim or (feature is not None and theirs is not None and theirs != feature):
        raise StoreMismatchError(
            f"store {store_url} holds {theirs or 'unknown'} features of dimension {reader.dim} (version {latest}); "
            f"this build has {feature or 'unknown'} features of dimension {dim}: use another store")


def _published(store_url: str, record: dict) -> str | None:
    """The version an earlier run of this very build published (kept spill folders only)."""
    from ..storage.codebook_store import CodebookStore

    version = record.get("version")
    return version if version and version in CodebookStore(store_url).versions() else None


def build_from_observations(source: ObservationSource, store_url: str | Path, config: BuildConfig = BuildConfig(),
                            spill_dir: str | Path | None = None, *, meta: dict | None = None, db_names=None,
                            db_global: np.ndarray | None = None, transform_arrays: dict | None = None,
                            progress: bool = True) -> str:
    """Build and publish a version from fused observations instead of images (same spill and
    reduce path as `build_map`). Returns the version id."""
    from .ray_runtime import init_ray

    init_ray()
    store_url = str(store_url)
    spill = SpillDir(spill_dir if spill_dir is not None else default_spill_dir(store_url))
    record = spill.claim(f"obs-{config.fingerprint()}-{source.fingerprint()}", store_url)
    if (done := _published(store_url, record)) is not None:
        return done
    check_store_compatible(store_url, source.dim, ((meta or {}).get("local_features") or {}).get("name"))
    t0 = time.perf_counter()
    write_point_tables(spill, source.num_points, config.chunk_points, source.points, source.expected_counts)
    record["map"] = run_observation_shards(source, spill, config, progress=progress)
    spill.write_record(record)
    meta = {"format": CODEBOOK_FORMAT, "version": CODEBOOK_VERSION, "source": source.fingerprint(), **(meta or {})}
    version = _reduce_and_publish(store_url, spill, record, config,
                                  {"num_points": source.num_points, "dim": source.dim, "meta": meta,
                                   "db_names": db_names, "db_global": db_global, "transform_arrays": transform_arrays},
                                  progress)
    logger.info("published %s from %s in %.1f s", version, source.fingerprint(), time.perf_counter() - t0)
    return version


# ----------------------------------------------------------------------------- the image path


@dataclass
class ImageBuildPlan:
    """What `plan_image_build` prepared: the spill folder and the fitted state the actors need."""

    spill: SpillDir
    store_url: str
    images_root: str
    feature_dir: str | None
    num_points: int
    num_shards: int
    dim: int
    global_dim: int
    truncation_state: dict[str, np.ndarray]
    global_state: dict[str, np.ndarray]
    record: dict
    meta: dict


def _sample(names: list[str], n: int | None) -> list[str]:
    """`n` names spread evenly over the list (all of them for None or n >= len)."""
    if n is None or n >= len(names):
        return list(names)
    return [names[i] for i in np.linspace(0, len(names) - 1, n).round().astype(int)]


def fit_database_models(names: list[str], config: BuildConfig, images_root: str | Path,
                        feature_dir: str | Path | None, reconstruction=None) -> tuple[dict, dict, int]:
    """Fit the global model and the truncation on a sample of database images, in this process.

    Returns (global_state, truncation_state, global dimension G). The global model's sample is
    `config.fit_sample_images` names spread evenly over `names` (image-id order), a fitted
    truncation's `config.truncation_fit_images` names spread the same way. A global
    model that trains on the database poses (`needs_poses`, e.g. the map-trained place
    descriptor) trains on all of `names` with their poses in `reconstruction`.
    """
    from ..pipeline.features.registry import feature_spec
    from ..pipeline.fusion import make_truncation
    from .build.encode import ImageEncoder

    feature, global_ = replace(config.feature, device="cpu"), config.global_.replace(device="cpu")
    encoder = ImageEncoder(feature, global_, images_root, feature_dir)
    sample = _sample(names, config.fit_sample_images)
    extractor = encoder.global_extractor
    if getattr(extractor, "needs_poses", False):
        from ..pipeline.global_features.place_training import DatabaseViews

        if reconstruction is None:
            raise ConfigError(f"the global descriptor {global_.name} trains on the database poses: pass the model")
        logger.info("training %s on the %d database images and their poses", global_.name, len(names))
        extractor.fit(images=(encoder.image(n) for n in names), views=DatabaseViews.from_reconstruction(reconstruction, names))
    elif extractor.needs_fit:
        logger.info("fitting %s on %d of %d database images", global_.name, len(sample), len(names))
        if encoder.share_local:
            extractor.fit(local=[encoder.local(n) for n in sample])
        else:  # a generator: the sample's images are read one at a time
            extractor.fit(images=(encoder.image(n) for n in sample))
    truncation = make_truncation(config.fusion.truncation, extractor.dim, feature_spec(feature.name).dim)
    if truncation.needs_fit:
        fit_names = _sample(names, config.truncation_fit_images)
        logger.info("fitting the %s truncation on %d of %d database images", truncation.name, len(fit_names), len(names))
        truncation.fit(np.stack([encoder.encode(n)[1] for n in tqdm(fit_names, desc="truncation fit", leave=False)]))
    return extractor.state(), truncation.state(), int(extractor.dim)


def _save_fit(spill: SpillDir, global_state: dict, truncation_state: dict, global_dim: int) -> None:
    arrays = {f"global/{k}": v for k, v in global_state.items()}
    arrays.update({f"truncation/{k}": v for k, v in truncation_state.items()})
    spill.save_fit({**arrays, "global_dim": np.array(global_dim)})


def _load_fit(spill: SpillDir) -> tuple[dict, dict, int] | None:
    arrays = spill.load_fit()
    if arrays is None:
        return None

    def part(prefix):
        return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
    return part("global/"), part("truncation/"), int(arrays["global_dim"])


def _write_shard_inputs(spill: SpillDir, rec, image_ids: list[int], point_ids: np.ndarray, shard_images: int) -> int:
    """One input file per shard of `shard_images` consecutive images (skipping those present)."""
    num_shards = -(-len(image_ids) // shard_images)
    for shard in tqdm(range(num_shards), desc="shard inputs", unit="shard", disable=num_shards < 2):
        if spill.shard_input(shard).is_file():
            continue
        ids = image_ids[shard * shard_images:(shard + 1) * shard_images]
        names, offsets, dense, idxs, xy = [], [0], [], [], []
        for image_id in ids:
            image = rec.image(image_id)
            names.append(image.name)
            idx = np.asarray(image.get_observation_point2D_idxs(), dtype=np.int64)
            points2D = image.get_observation_points2D()  # same order as the indices
            pids = np.array([p.point3D_id for p in points2D], dtype=np.int64)
            dense.append(np.searchsorted(point_ids, pids))
            idxs.append(idx)
            xy.append(np.array([p.xy for p in points2D], dtype=np.float64).reshape(-1, 2))
            offsets.append(offsets[-1] + len(idx))
        spill.save_shard_input(shard, {"names": np.array(names, dtype=str), "image_ids": np.array(ids, np.int64),
                                       "offsets": np.array(offsets, np.int64), "dense_idx": np.concatenate(dense),
                                       "point2D_idxs": np.concatenate(idxs), "xy": np.concatenate(xy)})
    return num_shards


def check_build_model(rec: pycolmap.Reconstruction, model_path: str | Path) -> None:
    """Refuse a model (pycolmap.Reconstruction read from `model_path`) that no codebook can be
    built from: one without 3D points, or with images without a pose (observations are only
    meaningful for images whose pose the points were triangulated with). Raises CodebookError
    naming the model and the unposed images (the first 10)."""
    if rec.num_points3D() == 0:
        raise CodebookError(f"the model {model_path} has no 3D points: nothing to build a codebook from")
    unposed = [rec.image(i).name for i in sorted(rec.images) if not rec.image(i).has_pose]
    if unposed:
        raise CodebookError(f"{len(unposed)} image(s) of {model_path} have no pose: {', '.join(unposed[:10])}"
                            f"{' ...' if len(unposed) > 10 else ''} (register them or remove them from the model)")


def plan_image_build(model_path: str | Path, images_root: str | Path, store_url: str | Path,
                     config: BuildConfig = BuildConfig(), feature_dir: str | Path | None = None,
                     spill_dir: str | Path | None = None) -> ImageBuildPlan:
    """Step 1 (driver): read the model, fit on the sample, write shard inputs and point tables."""
    from ..pipeline.features.registry import feature_spec
    from ..storage.colmap import read_model

    store_url = str(store_url)
    spill = SpillDir(spill_dir if spill_dir is not None else default_spill_dir(store_url))
    identity = "|".join(str(Path(p).absolute()) if p is not None else "-" for p in (model_path, images_root, feature_dir))
    record = spill.claim(f"img-{config.fingerprint()}-{identity}", store_url)

    rec = read_model(model_path)
    check_build_model(rec, model_path)
    image_ids = sorted(rec.images.keys())
    names = [rec.image(i).name for i in image_ids]
    point_ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)

    fitted = _load_fit(spill)
    if fitted is None:  # fitted once; a resumed build reuses it (k-means need not be reproducible)
        fitted = fit_database_models(names, config, images_root, feature_dir, rec)
        _save_fit(spill, *fitted)
    global_state, truncation_state, global_dim = fitted

    def table(start, stop):
        pts = [rec.point3D(int(p)) for p in point_ids[start:stop]]
        return point_ids[start:stop], np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)

    def track_lengths(start, stop):
        lengths = np.array([rec.point3D(int(p)).track.length() for p in point_ids[start:stop]], dtype=np.int64)
        if lengths.min() < 1:
            bad = int(np.argmin(lengths))
            raise CodebookError(f"3D point {point_ids[start + bad]} has no observations (empty track)")
        return lengths

    write_point_tables(spill, len(point_ids), config.chunk_points, table, track_lengths)
    num_shards = _write_shard_inputs(spill, rec, image_ids, point_ids, config.shard_images)
    dim = feature_spec(config.feature.name).dim
    tstate = {k: np.asarray(v) for k, v in truncation_state.items()}
    meta = codebook_meta(config.fusion, tstate, config.feature, config.global_, model=model_path,
                         feature_store=feature_dir,  # the store publishes num_observations
                         build={"job": "fuseloc.jobs.build_map", "shards": num_shards,
                                "shard_images": config.shard_images, "num_images": len(names),
                                "fit_sample_images": len(_sample(names, config.fit_sample_images)),
                                "truncation_fit_images": len(_sample(names, config.truncation_fit_images))})
    logger.info("plan: %d images in %d shards, %d points in %d ranges, D=%d, G=%d, %s", len(names), num_shards,
                len(point_ids), -(-len(point_ids) // config.chunk_points), dim, global_dim, config.fusion.tag)
    return ImageBuildPlan(spill=spill, store_url=store_url, images_root=str(images_root),
                          feature_dir=None if feature_dir is None else str(feature_dir), num_points=len(point_ids),
                          num_shards=num_shards, dim=dim, global_dim=global_dim, truncation_state=truncation_state,
                          global_state=global_state, record=record, meta=meta)


def run_image_shards(plan: ImageBuildPlan, config: BuildConfig, shards: Sequence[int] | None = None,
                     progress: bool = True) -> dict:
    """Step 2: the shards without a marker (or just `shards`) through the actor pool."""
    import ray

    from .build.encode import ShardEncoder

    wanted = range(plan.num_shards) if shards is None else shards
    todo = [s for s in wanted if plan.spill.shard_done(s) is None]
    plan.spill.reset_attempts()
    feature, global_ = config.for_actor()
    pool = ray.data.ActorPoolStrategy(min_size=min(config.actors_min, max(1, len(todo))),
                                      max_size=min(config.actors_max, max(1, len(todo))),
                                      max_tasks_in_flight_per_actor=config.max_shards_per_actor)
    stats = _map_shards(
        todo, ShardEncoder, desc="images", progress=progress, compute=pool, worker_retries=config.worker_retries,
        fn_constructor_kwargs={
            "feature": feature, "global_": global_, "fusion": config.fusion,
            "truncation_state": plan.truncation_state, "global_state": plan.global_state,
            "images_root": plan.images_root, "feature_dir": plan.feature_dir, "spill_root": str(plan.spill.root),
            "chunk_points": config.chunk_points, "num_points": plan.num_points,
            "keypoint_tolerance_px": config.keypoint_tolerance_px, "skip_bad_images": config.skip_bad_images,
            "worker_retries": config.worker_retries},  # a killed actor is restarted, its shard retried (bounded)
        num_cpus=config.cpus_per_actor, **({"num_gpus": config.gpus_per_actor} if config.gpus_per_actor else {}))
    stats["skipped_shards"] += len(wanted) - len(todo)
    return stats


def collect_db_globals(plan: ImageBuildPlan) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: database names `[M]` and global descriptors `[M x G]` float32, in image-id order."""
    missing = [s for s in range(plan.num_shards) if plan.spill.shard_done(s) is None]
    if missing:
        raise FuseLocError(f"{len(missing)} of {plan.num_shards} shards are not finished (e.g. shard {missing[0]}): "
                           "run the map stage first")
    names = np.empty(0, dtype=str)  # images skipped as unreadable (skip_bad_images) are not among them
    db_global = np.zeros((0, plan.global_dim), np.float32)
    parts_n, parts_g = [], []
    for shard in range(plan.num_shards):
        data = plan.spill.load_globals(shard)
        parts_n.append(data["names"])
        parts_g.append(data["descriptors"])
    if parts_n:
        names, db_global = np.concatenate(parts_n), np.concatenate(parts_g).astype(np.float32)
    return names, db_global


def skipped_images(plan: ImageBuildPlan) -> list[str]:
    """Names of the images the finished shards skipped as unreadable (`skip_bad_images`)."""
    return sorted(n for s in range(plan.num_shards) for n in (plan.spill.shard_done(s) or {}).get("skipped_images", []))


def build_map(model_path: str | Path, images_root: str | Path, store_url: str | Path,
              config: BuildConfig = BuildConfig(), feature_dir: str | Path | None = None,
              spill_dir: str | Path | None = None, progress: bool = True) -> str:
    """Build the codebook of a COLMAP model on Ray and publish it in the store; returns the version.

    model_path: COLMAP model whose points2D are the local features' keypoints (e.g. from
        `triangulate_map`); images_root: folder the model's image names are relative to.
    store_url: a `CodebookStore` location; feature_dir: a FeatureStore folder with precomputed
        features (e.g. the map's `features/<tag>`), used where it has an image.
    spill_dir: the resumable work folder (default `<store>.spill`; deleted after publishing
        unless `config.keep_spill`). Starts a local Ray cluster unless one is initialised or
        `RAY_ADDRESS` names one (`jobs.ray_runtime.init_ray`).
    """
    from .ray_runtime import init_ray

    init_ray()
    t0 = time.perf_counter()
    plan = plan_image_build(model_path, images_root, store_url, config, feature_dir, spill_dir)
    if (done := _published(plan.store_url, plan.record)) is not None:
        logger.info("this build was published already as %s", done)
        return done
    check_store_compatible(plan.store_url, plan.dim, config.feature.name)
    plan.record["map"] = run_image_shards(plan, config, progress=progress)
    plan.spill.write_record(plan.record)
    skipped = skipped_images(plan)
    if skipped:
        logger.warning("skipped %d unreadable database image(s) (skip_bad_images): %s", len(skipped), ", ".join(skipped))
        plan.meta["build"]["skipped_images"] = skipped
    names, db_global = collect_db_globals(plan)
    version = _reduce_and_publish(
        plan.store_url, plan.spill, plan.record, config,
        {"num_points": plan.num_points, "dim": plan.dim, "meta": plan.meta, "db_names": names, "db_global": db_global,
         "transform_arrays": {"truncation": plan.truncation_state, "global_state": plan.global_state}},
        progress)
    logger.info("built %s: %d points from %s in %.1f s", version, plan.num_points, model_path, time.perf_counter() - t0)
    return version
