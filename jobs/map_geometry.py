"""Map geometry on Ray: `triangulate_map`'s stages with extraction and matching sharded over workers.

    model = triangulate_map_on_ray("data/images", "data/model", feature, MatcherConfig("mnn"), "maps/",
                                   geometry=GeometryConfig(actors=2))
    fuseloc map triangulate data/city/dataset.json --feature sift --out maps/ --actors 2

The stages are pipeline/triangulation.py's, the very functions the single-process
`triangulate_map` chains (a map below `GeometryConfig.ray_min_images` images, or `actors=0`,
runs those in this process instead):

0. `plan_map` (driver): the reference checked, the pairs chosen and written to `pairs.txt`; the
   posed reference (no points) written to `geometry/reference/` for the workers.
1. Extraction: shards of `shard_images` images (name order) through a Ray Data actor pool of
   `actors` workers. A worker reads its images and runs `extract_map_features` on them: one
   FeatureStore file per image, written atomically, so shards write disjoint files and a killed
   worker leaves complete files or none. Images already in the store are skipped (resumable per
   image); a shard whose images are all stored is not dispatched.
2. Matching + verification against the known poses: shards of `shard_pairs` consecutive pairs
   (pairs come grouped by their first image, so a worker's feature cache hits) through the same
   kind of pool; a worker runs `match_and_verify` on its shard and writes one pair-match file
   (storage/pairs.py, atomic) `geometry/matches/shard-000042.npz`. A file that reads back and
   was computed for this shard's pairs and settings (its key) is done and skipped by a re-run;
   an unreadable or stale one is redone.
3. (driver) the shard files in shard order, i.e. in pair order, into `write_database`;
4. (driver) `triangulate_database`: pycolmap's triangulator, once.

With the same features, the database holds the same matches in the same order as the single-
process path's, so the models agree (tests/test_ray_geometry.py states how closely).

Fault tolerance is the build's (jobs/build_map.py `_map_shards`): Ray Data restarts a dead
actor and re-runs its shard; each start of a shard is counted in the work folder
(`SpillDir.start_attempt`), so a shard whose worker dies more than `worker_retries` times fails
with a clear error instead of retrying forever. An error inside a shard (an unreadable image, a
bad feature file) comes back to the driver as a FuseLocError naming the shard and its cause.

Work folder `<map run>/geometry/`: `reference/` (COLMAP model), `extract/attempts/`,
`match/attempts/`, `matches/shard-*.npz`; the match files are deleted once the model is written
unless `keep_work` (the database holds the same).
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..core.errors import ConfigError, FuseLocError
from ..core.features import FeatureConfig
from ..pipeline.triangulation import MapPaths, MapPlan, PairMatches, TriangulationConfig

logger = logging.getLogger(__name__)

GEOMETRY_DIR = "geometry"
#: workers of `GeometryConfig(actors=None)` on a large map: of 1 and 2, the faster measured on
#: 2 cores (bench/geometry_scaling.py, docs/scale.md "Map geometry on Ray")
AUTO_ACTORS = 2


@dataclass(frozen=True)
class GeometryConfig:
    """How the map's geometry runs.

    actors: workers of each Ray stage (an actor pool of that size, `cpus_per_actor` each);
        0 runs every stage in this process, without Ray (`pipeline.triangulation.triangulate_map`);
        None (default): `AUTO_ACTORS` workers for a map of at least `ray_min_images` images,
        else in this process (`actors_for`).
    ray_min_images: the smallest map `actors=None` sends to Ray. Measured on the shared 2-core
        machine (bench/geometry_scaling.py, docs/scale.md): 64 images took 1.4x longer on 2 Ray
        workers than in process (the actor pools' start-up), city-small's 304 the same time; so
        Ray from 300 images, where it costs nothing and its shards resume and spread over a cluster.
    shard_images / shard_pairs: images per extraction shard, consecutive pairs per matching
        shard (the units of work and of resumption).
    worker_retries: how often a shard whose worker died is started again (then it fails).
    keep_work: keep the match shards after the model is written.
    """

    actors: int | None = None
    ray_min_images: int = 300
    shard_images: int = 16
    shard_pairs: int = 128
    cpus_per_actor: float = 1.0
    worker_retries: int = 3
    keep_work: bool = False

    def __post_init__(self):
        if self.actors is not None and self.actors < 0:
            raise ConfigError(f"GeometryConfig.actors must be >= 0 (0: in this process), got {self.actors}")
        for name in ("shard_images", "shard_pairs"):
            if getattr(self, name) < 1:
                raise ConfigError(f"GeometryConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.cpus_per_actor <= 0 or self.worker_retries < 0:
            raise ConfigError("GeometryConfig needs cpus_per_actor > 0 and worker_retries >= 0")

    def actors_for(self, num_images: int) -> int:
        """The workers for a map of `num_images` images (0: in this process)."""
        if self.actors is not None:
            return self.actors
        return AUTO_ACTORS if num_images >= self.ray_min_images else 0


def _chunks(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


class _Work:
    """Paths of the work folder (see the module doc)."""

    def __init__(self, paths: MapPaths):
        self.root = paths.root / GEOMETRY_DIR

    @property
    def reference(self) -> Path:
        return self.root / "reference"

    def attempts(self, stage: str):
        from .build.spill import SpillDir

        return SpillDir(self.root / stage)

    def matches(self, shard: int) -> Path:
        return self.root / "matches" / f"shard-{shard:06d}.npz"


def _match_key(plan: MapPlan, pairs: list[tuple[str, str]]) -> str:
    """What a match shard was computed for: the features (their tag, as the store's folder names
    them), the matcher (but where it runs), the verification threshold and the shard's pairs."""
    matcher = plan.matcher_config
    matcher = asdict(matcher) if hasattr(matcher, "__dataclass_fields__") else {"name": str(matcher)}
    matcher.pop("device", None)
    text = json.dumps({"feature": plan.feature_config.tag, "matcher": matcher,
                       "max_epipolar_px": plan.max_epipolar_px, "pairs": pairs}, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()


def _read_match_shard(path: Path, key: str) -> list[PairMatches] | None:
    """The shard's pairs, or None when the file is missing, unreadable or another shard's."""
    from ..storage.pairs import read_pair_matches

    if not path.is_file():
        return None
    try:
        rows, stored = read_pair_matches(path)
    except FuseLocError as e:
        logger.warning("redoing match shard %s: %s", path.name, e)
        return None
    if stored != key:
        logger.warning("redoing match shard %s: computed for other pairs or settings", path.name)
        return None
    return [PairMatches(*row) for row in rows]


# ----------------------------------------------------------------------------- the workers


def _worker_plan(spec: dict) -> MapPlan:
    """The driver's MapPlan rebuilt in a worker (pycolmap models do not pickle: the reference
    travels as the work folder's COLMAP model, the pairs as the run's pairs.txt)."""
    from ..storage.colmap import read_model
    from ..storage.pairs import read_pairs

    paths = MapPaths(Path(spec["root"]))
    reference = read_model(_Work(paths).reference)
    return MapPlan(paths=paths, images_root=Path(spec["images_root"]), reference=reference,
                   names=sorted(im.name for im in reference.images.values()), pairs=read_pairs(paths.pairs),
                   feature_config=spec["feature_config"], matcher_config=spec["matcher_config"],
                   config=spec["config"], feature_dir=Path(spec["feature_dir"]), t_start=time.perf_counter())


class ShardFailed(FuseLocError):
    """A shard of the geometry job failed; the message names the stage, the shard and the cause."""


def _describe(stage: str, items: list) -> str:
    """`2 images from db/0001.png` / `128 pairs from db/0001.png db/0002.png`."""
    first = " ".join(items[0]) if isinstance(items[0], tuple) else items[0]
    return f"{len(items)} {'images' if stage == 'extract' else 'pairs'} from {first}"


class _ShardWorker:
    """Ray Data actor base: a batch of shard ids -> one statistics row per shard. Any error of
    a shard becomes a FuseLocError naming the stage and shard (returned in its row, re-raised
    by the driver); a start beyond the retry budget fails (`SpillDir.start_attempt`)."""

    stage = ""

    def __init__(self, spec: dict, shard_size: int, worker_retries: int):
        self.plan = _worker_plan(spec)
        self.shard_size, self.worker_retries = shard_size, worker_retries
        self.attempts = _Work(self.plan.paths).attempts(self.stage)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from .build.rows import shard_rows

        return shard_rows(batch["shard"], self._timed)

    def _timed(self, shard: int) -> dict:
        t_wall, t_cpu = time.perf_counter(), time.process_time()
        items = self.items(shard)
        self.attempts.start_attempt(shard, self.worker_retries, f"{self.stage}: {_describe(self.stage, items)}")
        try:
            row = self.run(shard, items)
        except Exception as e:  # noqa: BLE001 (ours or a library's: reported with its shard, not as a Ray traceback)
            raise ShardFailed(f"{self.stage} shard {shard} ({_describe(self.stage, items)}): "
                              f"{type(e).__name__}: {e}") from e
        return {"shard": shard, "skipped": False, **row, "seconds_wall": time.perf_counter() - t_wall,
                "seconds_cpu": time.process_time() - t_cpu}


class ExtractShards(_ShardWorker):
    """Extraction shards: the shard's images read here and their features written to the store."""

    stage = "extract"

    def items(self, shard: int) -> list[str]:
        return _chunks(self.plan.names, self.shard_size)[shard]

    def run(self, shard: int, names: list[str]) -> dict:
        from ..pipeline.triangulation import extract_map_features

        extract_map_features(self.plan, names)
        return {"images": len(names), "observations": 0}


class MatchShards(_ShardWorker):
    """Matching shards: the shard's pairs matched, verified and written as one pair-match file."""

    stage = "match"

    def __init__(self, spec: dict, shard_size: int, worker_retries: int):
        from ..pipeline.matchers import get_matcher

        super().__init__(spec, shard_size, worker_retries)
        self.matcher = get_matcher(self.plan.matcher_config)  # a network loads once per actor

    def items(self, shard: int) -> list[tuple[str, str]]:
        return _chunks(self.plan.pairs, self.shard_size)[shard]

    def run(self, shard: int, pairs: list[tuple[str, str]]) -> dict:
        from ..pipeline.triangulation import match_and_verify
        from ..storage.pairs import write_pair_matches

        verified = list(match_and_verify(self.plan, pairs, self.matcher, progress=False))
        write_pair_matches(_Work(self.plan.paths).matches(shard),
                           [(p.name0, p.name1, p.matches, p.inliers) for p in verified], _match_key(self.plan, pairs))
        return {"images": 0, "observations": sum(len(p.inliers) for p in verified)}


# ----------------------------------------------------------------------------- the driver


def _run_stage(worker: type, todo: list[int], spec: dict, shard_size: int, actors: int, geometry: GeometryConfig,
               progress: bool) -> float:
    """The shards `todo` through an actor pool of `actors` workers (`_map_shards`);
    returns the CPU seconds the workers spent on them."""
    import ray

    from .build_map import _map_shards

    work = _Work(MapPaths(Path(spec["root"])))
    work.attempts(worker.stage).reset_attempts()
    if not todo:
        return 0.0
    size = min(actors, len(todo))
    # one shard in flight per actor: shards are seconds long, and a queue would leave the last
    # shards waiting behind one busy actor while the other idles
    pool = ray.data.ActorPoolStrategy(size=size, max_tasks_in_flight_per_actor=1)
    stats = _map_shards(todo, worker, desc=f"geometry {worker.stage}", progress=progress, compute=pool,
                        worker_retries=geometry.worker_retries, num_cpus=geometry.cpus_per_actor,
                        fn_constructor_kwargs={"spec": spec, "shard_size": shard_size,
                                               "worker_retries": geometry.worker_retries})
    return float(stats.get("seconds_cpu", 0.0))


def _write_reference(plan: MapPlan, work: _Work) -> None:
    from ..storage.colmap import write_model

    tmp = work.root / "reference.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write_model(plan.reference, tmp)
    shutil.rmtree(work.reference, ignore_errors=True)
    tmp.replace(work.reference)


def triangulate_map_on_ray(images_root: str | Path, reference_model, feature_config: FeatureConfig, matcher_config,
                           out_dir: str | Path, pairs=None, config: TriangulationConfig = TriangulationConfig(),
                           feature_dir: str | Path | None = None, geometry: GeometryConfig = GeometryConfig(),
                           progress: bool = True, ray_init: dict | None = None) -> Path:
    """`pipeline.triangulation.triangulate_map` (same arguments, same run folder, same model)
    with extraction and matching sharded over Ray workers (`geometry.actors_for` the map's
    size; 0: the single-process stages); triangulation once, here. Re-running resumes: stored
    features and finished match shards are reused. Ray: the initialised session, else
    `init_ray(**ray_init)` (a local cluster unless `$RAY_ADDRESS` or its `address` names one).
    Returns the model folder.

    map.json gains `geometry` (the configuration; per Ray stage its shards and how many were
    done before this run) and `stages`: wall and CPU seconds per stage (CPU: this process's
    plus, for extract and match on Ray, the workers')."""
    from ..pipeline.triangulation import (
        StageClock,
        plan_map,
        triangulate_database,
        triangulate_plan,
        update_map_info,
        write_database,
    )
    from ..storage.feature_store import FeatureStore
    from .ray_runtime import init_ray

    clock = StageClock()
    with clock("plan"):
        plan = plan_map(images_root, reference_model, feature_config, matcher_config, out_dir, pairs, config,
                        feature_dir)
    actors = geometry.actors_for(len(plan.names))
    if actors == 0:
        logger.info("geometry: %d images, in this process", len(plan.names))
        return triangulate_plan(plan, clock=clock)
    work = _Work(plan.paths)
    with clock("reference"):  # the workers' copy of the posed model
        _write_reference(plan, work)
    with clock("ray start"):
        init_ray(**(ray_init or {}))
    spec = {"root": str(plan.paths.root), "images_root": str(plan.images_root), "feature_config": feature_config,
            "matcher_config": matcher_config, "config": config, "feature_dir": str(plan.feature_dir)}
    record = {"actors": actors, "shard_images": geometry.shard_images, "shard_pairs": geometry.shard_pairs}

    image_shards = _chunks(plan.names, geometry.shard_images)
    with clock("extract") as lap:
        store = FeatureStore(plan.feature_root)
        todo = [s for s, names in enumerate(image_shards) if any(n not in store for n in names)]
        logger.info("geometry: %d images in %d shards, %d to extract", len(plan.names), len(image_shards), len(todo))
        lap.extra_cpu = _run_stage(ExtractShards, todo, spec, geometry.shard_images, actors, geometry, progress)
    record["extract"] = {"shards": len(image_shards), "done_before": len(image_shards) - len(todo)}

    pair_shards = _chunks(plan.pairs, geometry.shard_pairs)
    keys = [_match_key(plan, shard_pairs) for shard_pairs in pair_shards]
    with clock("match") as lap:
        todo = [s for s in range(len(pair_shards)) if _read_match_shard(work.matches(s), keys[s]) is None]
        logger.info("geometry: %d pairs in %d shards, %d to match", len(plan.pairs), len(pair_shards), len(todo))
        lap.extra_cpu = _run_stage(MatchShards, todo, spec, geometry.shard_pairs, actors, geometry, progress)
    record["match"] = {"shards": len(pair_shards), "done_before": len(pair_shards) - len(todo)}

    def shard_matches():
        for s in range(len(pair_shards)):  # shard order is pair order: the single-process database's
            rows = _read_match_shard(work.matches(s), keys[s])
            if rows is None:
                raise FuseLocError(f"match shard {s} is missing or unreadable after the match stage: {work.matches(s)}")
            yield from rows

    with clock("database"):
        counts = write_database(plan, shard_matches())
    with clock("triangulate"):
        model = triangulate_database(plan, counts)
    if not geometry.keep_work:
        shutil.rmtree(work.root / "matches", ignore_errors=True)
    update_map_info(plan.paths, geometry=record, stages=clock.record())
    logger.info("geometry on Ray (%d actors): %s", actors,
                ", ".join(f"{k} {v['wall_s']:.1f} s" for k, v in clock.record().items()))
    return model
