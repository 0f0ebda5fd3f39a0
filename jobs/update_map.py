"""Incremental map updates on Ray: new posed database images -> a child codebook version.

    version = update_map("maps/v1/map-sift-k1024-r800-mnn", "data/new_images_model", "data/images",
                         "stores/city", "maps/v2")
    fuseloc map update maps/v1/map-sift-k1024-r800-mnn --new-model data/new_model --images data/images \\
        --store stores/city --out maps/v2

Two stages, each usable on its own:

1. `pipeline.map_update.update_map_geometry`: the new images' features, pairs with their
   covisible old and new images only, matching, verification and incremental triangulation with
   the old points kept. Writes the updated map folder and `update.npz` (`NewObservations`).
2. `update_codebook`: only the new observations are fused and added to the stored per-point
   sums and counts; nothing of the old observations is recomputed. It reuses the build's Ray
   path (jobs/build_map.py): the new images are shards for the build's actor pool
   (`run_image_shards`, THE fuse, their global descriptors computed with the parent's model);
   old images whose unmatched keypoints now observe new points are fused from their stored
   local features and their stored global descriptor (Ray tasks, no network, no pixels); both
   spill per-range partial sums with the build's `spill_partials`, and the build's reduce
   (`run_reduce`) writes the touched chunks. The parent's rows of a touched chunk enter the
   reduce as one more partial file, so `new sums = parent sums + delta` comes out of the same
   code, and an untouched point of a touched chunk keeps its bits (one float32 addend survives
   the float64 sum exactly). `CodebookStore.begin_update` shares every untouched chunk with
   the parent (hard links); the touched ones are released from sharing
   (`VersionWriter.release`) before the reduce writes them (copy-on-write). New points are
   appended (their pycolmap ids are larger than every old one). The version is published only
   when everything succeeded; any error aborts the staged version.

The global model and the truncation stay the parent's (refitting them would change every
point); the new images' global descriptors are appended to `db_global`.

Cost: stage 1 extracts k new images and matches about k x (pairs per image) pairs; stage 2
runs the networks on the k new images only, reads the stored features of the old images that
gained observations, and rewrites the touched chunks. Neither reads old images' pixels or old
observations, so the work follows the new images and their neighbourhood, not the map. What
still grows with the map: reading the model, COLMAP's observation bookkeeping over it, and the
parent's point ids / database globals (bench/update_map.py measures update vs. full rebuild).
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)


def build_config_for_parent(meta: dict, base=None):
    """The BuildConfig of an update of a version with `meta`: its feature, global descriptor and
    fusion are the parent's (the query side reads them from the meta); `base` (a BuildConfig)
    gives the runtime settings (actors, shards, reduce tasks, spill). Raises FuseLocError for a
    version that does not record them (not built by `build_map`)."""
    from ..core.configs import config_from_dict
    from ..core.errors import FuseLocError
    from ..core.features import FeatureConfig
    from ..pipeline.fusion import FusionConfig
    from ..pipeline.global_features.base import GlobalConfig
    from .build.config import BuildConfig

    try:
        feature = config_from_dict(FeatureConfig, meta["local_features"]["config"])
        global_ = config_from_dict(GlobalConfig, meta["global_descriptor"]["config"])
        fusion = FusionConfig.from_dict(meta["fusion"])
    except (KeyError, TypeError) as e:
        raise FuseLocError(f"the parent codebook's meta does not record its features / global descriptor / fusion "
                           f"({e}): only versions built by `fuseloc map build` can be updated") from None
    return replace(base or BuildConfig(), feature=feature, global_=global_, fusion=fusion)


def _check_parent_matches_map(reader, rec, changes, map_dir) -> np.ndarray:
    """The parent version is the codebook of the map being updated: same point ids (the old
    ones), same database images in id order. Returns the parent's point ids `[P]`."""
    from ..pipeline.map_update import MapUpdateError

    new_points, new_images = set(changes.new_point_ids.tolist()), set(changes.new_image_ids.tolist())
    old_ids = np.array(sorted(p for p in rec.point3D_ids() if p not in new_points), dtype=np.int64)
    parent_ids = np.asarray(reader.point_ids[...], dtype=np.int64)
    if not np.array_equal(parent_ids, old_ids):
        raise MapUpdateError(f"codebook version {reader.version} ({len(parent_ids)} points) was not built from the "
                             f"map that {map_dir} updates ({len(old_ids)} old points, other ids)")
    old_names = [rec.image(i).name for i in sorted(rec.images) if i not in new_images]
    if list(reader.db_names) != old_names:
        raise MapUpdateError(f"codebook version {reader.version} has other database images than the map that "
                             f"{map_dir} updates ({len(reader.db_names)} vs {len(old_names)})")
    return parent_ids


def _write_shard_inputs(spill, rec, changes, image_ids: list[int], dense_of, shard_images: int, first_shard: int,
                       db_global: np.ndarray | None = None) -> list[int]:
    """The build's shard input files for the new observations of `image_ids`, shards numbered
    from `first_shard`; returns the shard ids. `db_global` `[len(image_ids) x G]`: the images'
    stored global descriptors, kept in the shard input for `_stored_shards`."""
    by_image: dict[int, list[int]] = {}
    for b, image_id in enumerate(changes.image_ids.tolist()):
        by_image.setdefault(image_id, []).append(b)
    shards = []
    for i in range(0, len(image_ids), shard_images):
        ids = image_ids[i:i + shard_images]
        names, offsets, dense, idxs, xy = [], [0], [], [], []
        for image_id in ids:
            image = rec.image(image_id)
            rows = np.array(by_image.get(image_id, []), dtype=np.int64)
            k = changes.point2D_idxs[rows]
            names.append(image.name)
            dense.append(dense_of(changes.point_ids[rows]))
            idxs.append(k)
            xy.append(np.array([image.points2D[int(j)].xy for j in k], dtype=np.float64).reshape(-1, 2))
            offsets.append(offsets[-1] + len(rows))
        arrays = {"names": np.array(names, dtype=str), "image_ids": np.array(ids, np.int64),
                  "offsets": np.array(offsets, np.int64), "dense_idx": np.concatenate(dense),
                  "point2D_idxs": np.concatenate(idxs), "xy": np.concatenate(xy)}
        if db_global is not None:
            arrays["db_global"] = np.asarray(db_global[i:i + shard_images], np.float32)
        shard = first_shard + len(shards)
        spill.save_shard_input(shard, arrays)
        shards.append(shard)
    return shards


def _stored_shards(batch: dict[str, np.ndarray], spill_root: str, feature_dir: str, fusion, truncation_state: dict,
                   chunk_points: int, num_points: int, tolerance: float | None,
                   worker_retries: int) -> dict[str, np.ndarray]:
    """Ray Data task body for old images' new observations: their local features come from the
    map's FeatureStore and their global descriptor from the parent version, so no network runs
    and no pixels are read (fused with THE fuse, spilled with the build's `spill_partials`)."""
    from ..pipeline.codebook import ImageObservations, _check_features
    from ..pipeline.fusion import Fuser, Truncation
    from ..storage.feature_store import FeatureStore
    from .build.rows import shard_rows
    from .build.spill import SpillDir, spill_partials

    spill, store = SpillDir(spill_root), FeatureStore(feature_dir)
    fuser = Fuser(fusion, Truncation.from_state(truncation_state))

    def encode(shard: int) -> dict:
        done = spill.shard_done(shard)
        if done is None:
            data = spill.load_shard_input(shard)
            spill.start_attempt(shard, worker_retries, f"images {', '.join(map(str, data['names']))}")
            offsets, dense, idxs, xy = data["offsets"], data["dense_idx"], data["point2D_idxs"], data["xy"]
            fused = []
            for j, name in enumerate(map(str, data["names"])):
                s, e = offsets[j], offsets[j + 1]
                local = store.get(name)
                _check_features(name, local, ImageObservations(dense[s:e], idxs[s:e], xy[s:e]),
                                fuser.truncation.out_dim, tolerance)
                fused.append(fuser(local.descriptors[idxs[s:e]], data["db_global"][j]))
            ranges = spill_partials(spill, shard, dense, np.concatenate(fused), chunk_points, num_points)
            done = spill.mark_shard_done(shard, images=len(data["names"]), observations=len(dense), ranges=ranges)
        return {"shard": shard, "images": done["images"], "observations": done["observations"], "skipped": False}

    return shard_rows(batch["shard"], encode)  # a FuseLocError travels back to the driver as itself


def update_codebook(updated_map: str | Path, images_root: str | Path, store_url: str | Path,
                    parent_version: str | None = None, config=None, spill_dir: str | Path | None = None,
                    progress: bool = True) -> str:
    """Publish the child of `parent_version` (None: the latest) for an updated map folder (from
    `update_map_geometry`: model/, map.json, update.npz). Returns the new version id.

    config: a BuildConfig for the runtime settings (actors, shard_images, reduce_tasks,
        keep_spill); features, global descriptor, fusion and chunking are the parent's.
    spill_dir: work folder (default `<updated_map>/spill`; removed after publishing unless
        `config.keep_spill`).
    """
    import ray

    from ..pipeline.codebook import codebook_meta
    from ..pipeline.map_update import UPDATE_FILE, MapUpdateError, NewObservations
    from ..pipeline.triangulation import MapPaths
    from ..storage.codebook_store import CodebookStore
    from ..storage.colmap import read_model
    from .build.reduce import run_reduce
    from .build.spill import SpillDir, write_partial
    from .build_map import ImageBuildPlan, _map_shards, run_image_shards
    from .ray_runtime import init_ray

    init_ray()
    t0 = time.perf_counter()
    store_url = str(store_url)
    paths = MapPaths(Path(updated_map))
    if not (paths.root / UPDATE_FILE).is_file():
        raise MapUpdateError(f"{paths.root} is not an updated map folder (no {UPDATE_FILE}: run update_map_geometry)")
    changes = NewObservations.load(paths.root / UPDATE_FILE)
    rec = read_model(paths.model)
    store = CodebookStore(store_url)
    parent_version = parent_version or store.latest()
    reader = store.open(parent_version)  # EmptyStoreError / VersionNotFound name the store
    parent_ids = _check_parent_matches_map(reader, rec, changes, paths.root)
    skipped = (reader.meta.get("build") or {}).get("skipped_images") or []
    if skipped:  # its counts miss those images' observations, which the map's tracks still hold
        raise MapUpdateError(f"codebook version {reader.version} skipped {len(skipped)} unreadable image(s) "
                             f"(e.g. {skipped[0]!r}): it does not match its map's tracks; rebuild it to update it")
    config = build_config_for_parent(reader.meta, config)
    # named new images must all join: an unreadable one fails the update instead of being skipped
    config = replace(config, chunk_points=reader.chunk_points, skip_bad_images=False)
    info = json.loads(paths.info.read_text())
    if info["feature"]["name"] != config.feature.name or Path(info["features"]).name != config.feature.tag:
        raise MapUpdateError(f"the map's features ({Path(info['features']).name}) are not the codebook's "
                             f"({config.feature.tag})")

    P, Q, C = len(parent_ids), len(changes.new_point_ids), reader.chunk_points
    new_ids = changes.new_point_ids

    def dense_of(pids: np.ndarray) -> np.ndarray:
        """Rows of the child codebook: old points keep theirs, new ones append in id order."""
        old = pids <= (parent_ids[-1] if P else -1)
        rows = np.where(old, np.searchsorted(parent_ids, pids), P + np.searchsorted(new_ids, pids))
        return rows.astype(np.int64)

    spill = SpillDir(spill_dir if spill_dir is not None else paths.root / "spill")
    if spill.root.exists():  # an update is cheap to redo; a stale folder would mix two updates
        shutil.rmtree(spill.root)
    record = spill.claim(f"upd-{config.fingerprint()}-{parent_version}-{paths.root.resolve()}", store_url)

    # Shards 0..S-1: every new image (each needs its global descriptor), through the build's
    # actor pool; then the old images with new observations (of new points), from stored
    # features and stored global descriptors; the parent's rows of the rewritten chunks last.
    new_images = set(changes.new_image_ids.tolist())
    old_images = sorted(set(changes.image_ids.tolist()) - new_images)
    new_shards = _write_shard_inputs(spill, rec, changes, sorted(new_images), dense_of, config.shard_images, 0)
    parent_global = np.asarray(reader.db_global[...], dtype=np.float32)
    parent_rows = {name: i for i, name in enumerate(reader.db_names)}
    old_shards = _write_shard_inputs(spill, rec, changes, old_images, dense_of, config.shard_images, len(new_shards),
                                     parent_global[[parent_rows[rec.image(i).name] for i in old_images]])
    parent_shard = len(new_shards) + len(old_shards)
    transform = reader.transform_arrays()
    truncation_state = transform.get("truncation", {})
    plan = ImageBuildPlan(spill=spill, store_url=store_url, images_root=str(images_root), feature_dir=info["features"],
                          num_points=P + Q, num_shards=len(new_shards), dim=reader.dim,
                          global_dim=int(parent_global.shape[1]), truncation_state=truncation_state,
                          global_state=transform.get("global_state", {}), record=record, meta=reader.meta)
    t_map = time.perf_counter()
    record["map"] = run_image_shards(plan, config, progress=progress)
    record["map_stored"] = _map_shards(
        old_shards, _stored_shards, desc="old images (stored features)", progress=progress,
        worker_retries=config.worker_retries,
        fn_kwargs={"spill_root": str(spill.root), "feature_dir": info["features"], "fusion": config.fusion,
                   "truncation_state": truncation_state, "chunk_points": C, "num_points": P + Q,
                   "tolerance": config.keypoint_tolerance_px, "worker_retries": config.worker_retries},
        compute=ray.data.TaskPoolStrategy(), num_cpus=1)
    t_map = time.perf_counter() - t_map

    # Database globals: the parent's, then the new images' (image-id order).
    fresh: dict[str, np.ndarray] = {}
    for shard in new_shards:
        data = spill.load_globals(shard)
        fresh.update({str(name): g for name, g in zip(data["names"], data["descriptors"])})
    new_names = [rec.image(i).name for i in sorted(new_images)]
    db_names = np.concatenate([reader.db_names, np.array(new_names, dtype=str)])
    db_global = np.concatenate([parent_global, np.stack([fresh[n] for n in new_names]).astype(np.float32)])

    touched = changes.touched_point_ids
    # the contract's keys describe the child (its map model now holds the new images)
    meta = {**reader.meta, **codebook_meta(config.fusion, truncation_state, config.feature, config.global_,
                                           model=paths.model, feature_store=info["features"])}
    meta["update"] = {"job": "fuseloc.jobs.update_map", "parent": parent_version, "map": str(paths.root.resolve()),
                      "new_images": len(new_names), "touched_points": int(len(touched)), "new_points": int(Q),
                      "new_observations": int(len(changes.point_ids))}
    writer = store.begin_update(parent_version, P + Q, meta=meta, db_names=db_names, db_global=db_global,
                                transform_arrays=transform)
    try:
        ranges = writer.chunk_ranges()
        released = set()
        for k in np.unique(dense_of(touched) // C).tolist() if len(touched) else []:
            released.update(writer.release(*ranges[k]))
        index = {r: k for k, r in enumerate(ranges)}
        todo = {index[r] for r in writer.missing_ranges()}
        child_ids = np.concatenate([parent_ids, new_ids])
        for k in sorted(todo):  # point tables + the parent's rows as one more partial file
            start, stop = ranges[k]
            ids = child_ids[start:stop]
            pts = [rec.point3D(int(p)) for p in ids]
            xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
            spill.save_points(k, ids, xyz, np.array([p.track.length() for p in pts], dtype=np.int64))
            if start < P:
                old = reader.read_range(start, min(stop, P), ("xyz", "sums", "counts"))
                if not np.array_equal(old.xyz, xyz[: len(old)]):
                    raise MapUpdateError(f"range {k}: the updated map moved old points (update_map_geometry never does)")
                write_partial(spill.partial(k, parent_shard), np.arange(len(old), dtype=np.int32), old.counts, old.sums)
        record["reduce"] = run_reduce(writer, store_url, spill, config.reduce_tasks, config.cpus_per_reducer, progress,
                                      max_retries=config.worker_retries)
        version = writer.publish()
    except BaseException:
        writer.abort()
        raise
    record.update({"version": version, "released_chunks": sorted(released), "rewritten_chunks": sorted(todo),
                   "shared_chunks": len(ranges) - len(todo), "seconds_map": t_map,
                   "encoded_images": len(new_images), "stored_images": len(old_images)})
    spill.write_record(record)
    if not config.keep_spill:
        shutil.rmtree(spill.root, ignore_errors=True)
    logger.info("published %s (child of %s): %d new images encoded, %d old images' new observations from stored "
                "features; %d touched + %d new points, %d new observations; %d of %d chunks rewritten, in %.1f s",
                version, parent_version, len(new_names), len(old_images), len(touched), Q, len(changes.point_ids),
                len(todo), len(ranges), time.perf_counter() - t0)
    return version


def update_map(map_dir: str | Path, new_images, images_root: str | Path, store_url: str | Path,
               out_dir: str | Path, parent_version: str | None = None, config=None,
               spill_dir: str | Path | None = None, progress: bool = True) -> str:
    """Add posed database images to a map and publish the codebook's child version; returns it.

    map_dir: the map run folder the parent version was built from (`triangulate_map`'s, or an
        earlier update's out_dir); new_images: COLMAP model (folder or pycolmap.Reconstruction)
        with the new images' poses and cameras; out_dir: the updated map folder.
    The new images are checked (pose, camera size, name) and the parent version is checked to
    be this map's codebook before any work; nothing is published when anything fails.
    """
    from ..pipeline.map_update import (
        MapUpdateError,
        check_new_images,
        read_map_info,
        update_map_geometry,
    )
    from ..pipeline.triangulation import MapPaths, _load_reference
    from ..storage.codebook_store import CodebookStore
    from ..storage.colmap import read_model

    store = CodebookStore(store_url)
    parent_version = parent_version or store.latest()
    reader = store.open(parent_version)
    read_map_info(map_dir)
    rec = read_model(MapPaths(Path(map_dir)).model)
    if reader.num_points != rec.num_points3D() or len(reader.db_names) != rec.num_images():
        raise MapUpdateError(f"codebook version {reader.version} ({reader.num_points} points, {len(reader.db_names)} "
                             f"images) was not built from the map {map_dir} ({rec.num_points3D()} points, "
                             f"{rec.num_images()} images)")
    new_rec = _load_reference(new_images)
    check_new_images(rec, new_rec, images_root)  # fail before any work
    update_map_geometry(map_dir, new_rec, images_root, out_dir)
    return update_codebook(out_dir, images_root, store_url, parent_version, config, spill_dir, progress)


# ----------------------------------------------------------------------------- CLI
