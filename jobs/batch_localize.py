"""Batch localization and evaluation of a whole query set on Ray Data.

    summary = localize_batch("data/dataset.json", "stores/city", BATCH_PRESETS["heavy"], "runs/heavy")

The query list becomes a Ray dataset (`ray.data.from_items`) run through two pipelined
`map_batches` stages, each on its own actor pool (`ActorPoolStrategy`):

1. `QueryFeatureActor` holds the local and global networks the codebook was built with (its
   `meta` records them) and reads + extracts each query image, or reads precomputed features
   (a FeatureStore folder, a query global descriptor .npz) when the config names them.
2. `QueryLocalizerActor` holds the codebook (put into the object store once by the driver) and
   its FAISS index, built once per actor, and runs fuse + search + PnP for a whole batch
   (`Localizer.localize_fused`: one index call per batch, the same result as one query at a time).

Each stage-2 batch is written at once, atomically, as one Parquet records file
`out_dir/parts/part-<digest>.parquet` (`storage.records`), so a killed job loses at most the
batches in flight and a re-run (`resume=True`) skips every query that already has a record.
The workers write these files themselves, so on a cluster `out_dir` (like the images) must be
on a file system every node sees. At the end the driver merges the parts into the
benchmark-format results `results-{label}.txt`, the records `records-{label}.parquet` and, when
the manifest has ground truth, the evaluation `summary.json` (`evaluate_files`); `batch.json`
holds the run's fingerprint (codebook content + localizer config: resuming against another map
or config is refused), its wall time and queries/s (start-up included) and the time to the
first localized batch (Ray Data buffers between the stages, so rates taken from the driver's
view of single batches mean little: bench/batch_throughput.py takes the steady-state rate
from two runs of different sizes).

Poses equal `jobs.localize_set.localize_queries` (the single-process path) for the same inputs
and RANSAC seed: the same extractors, the same float32 round trip the feature store applies,
the same Localizer.
"""
from __future__ import annotations

import hashlib
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import ConfigError, FuseLocError, ShapeError, UnknownNameError
from ..pipeline.hloc_baseline import HierarchicalConfig
from ..pipeline.localize import LOCALIZER_POSE, LOCALIZER_PRESETS, LocalizerConfig, localizer_preset
from ..pipeline.matchers import MatcherConfig

logger = logging.getLogger(__name__)

PARTS_DIR = "parts"
PART_GLOB = "part-*.parquet"
BATCH_NAME = "batch.json"


@dataclass(frozen=True)
class BatchConfig:
    """How to run a batch localization.

    localizer: variant, ratio test, index and RANSAC settings (the run's fingerprint with the map).
    method: "fuseloc" (the localizer) or "hloc", the hierarchical baseline with `hloc` and
        `matcher` (top-k retrieval over the codebook's database globals, 2D-2D matching against
        the database features the codebook records, lifted to 3D through its map model).
    version: codebook store version (None: the latest; a .npz codebook has one, its file name).
    features: precomputed query local features, a FeatureStore folder (e.g.
        `features/sift-k512-r640`); None: extracted from the images by stage 1.
    global_descriptors: precomputed query global descriptors (.npz, `write_global_descriptors`);
        None: computed by stage 1 (from the local features for VLAD, else from the image).
    batch_size: queries per actor call, and per records part file.
    extract_actors / match_actors: actor pool sizes; extract_cpus / match_cpus: CPUs per actor.
    num_threads: torch and FAISS threads per actor (actors are the unit of parallelism).
    label: output name (`results-{label}.txt`); None: `light`, `heavy-ratio0.9`, ...
    plots: draw the evaluation plots (error CDF, query map).
    """

    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    method: str = "fuseloc"
    hloc: HierarchicalConfig = field(default_factory=HierarchicalConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    version: str | None = None
    features: str | Path | None = None
    global_descriptors: str | Path | None = None
    batch_size: int = 8
    extract_actors: int = 1
    match_actors: int = 1
    extract_cpus: float = 1.0
    match_cpus: float = 1.0
    num_threads: int = 1
    label: str | None = None
    plots: bool = False

    def __post_init__(self):
        from .localize_set import METHODS

        if self.method not in METHODS:
            raise UnknownNameError("localization method", self.method, METHODS)
        for name in ("batch_size", "extract_actors", "match_actors", "num_threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"BatchConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("extract_cpus", "match_cpus"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"BatchConfig.{name} must be > 0, got {getattr(self, name)}")


#: Named configurations (`fuseloc batch localize --localizer NAME`): one per localizer preset
#: (`pipeline.localize.LOCALIZER_PRESETS`), so a batch run localizes as `fuseloc run` does, and
#: `hloc`, the hierarchical baseline at the same RANSAC and verification as the presets.
BATCH_PRESETS: dict[str, BatchConfig] = {
    **{name: BatchConfig(localizer=c) for name, c in LOCALIZER_PRESETS.items()},
    "hloc": BatchConfig(localizer=localizer_preset("light"), method="hloc",
                        hloc=HierarchicalConfig(pose=LOCALIZER_POSE)),
}


def batch_preset(name: str) -> BatchConfig:
    if name not in BATCH_PRESETS:
        raise UnknownNameError("batch preset", name, BATCH_PRESETS)
    return BATCH_PRESETS[name]


# ----------------------------------------------------------------------------- row encoding
# Rows travel between the stages as Arrow tables with a fixed schema: arrays as raw bytes plus
# their shape, so float32 keypoints/descriptors arrive bit-exact and ragged sizes need no
# tensor extension types.


def _to_bytes(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float32).tobytes()


def _from_bytes(b: bytes, rows: int, cols: int) -> np.ndarray:
    return np.frombuffer(b, dtype=np.float32).reshape(rows, cols)


def _camera_json(camera) -> str:
    return json.dumps({"model": camera.model.name, "width": int(camera.width), "height": int(camera.height),
                       "params": [float(p) for p in camera.params]})


def _camera(text: str):
    import pycolmap

    c = json.loads(text)
    return pycolmap.Camera(model=c["model"], width=c["width"], height=c["height"], params=c["params"])


def _as_stored(local):
    """`local` as a FeatureStore round trip returns it (float32 arrays, no meta): what the
    single-process path localizes with, so both paths see the very same numbers."""
    from ..core.features import LocalFeatures

    return LocalFeatures(keypoints=np.asarray(local.keypoints, np.float32),
                         descriptors=np.asarray(local.descriptors, np.float32),
                         scores=np.asarray(local.scores, np.float32), image_size=tuple(local.image_size))


def _limit_threads(num_threads: int) -> None:
    """Actors are the unit of parallelism (2 shared cores here): torch, FAISS and numpy's BLAS
    get `num_threads` each instead of one per core. Called once the actor's models are loaded;
    torch is not imported for it (reading precomputed features needs no torch: it costs
    seconds of actor start-up)."""
    from threadpoolctl import threadpool_limits

    torch, faiss = sys.modules.get("torch"), sys.modules.get("faiss")
    if torch is not None:
        torch.set_num_threads(num_threads)
    if faiss is not None:
        faiss.omp_set_num_threads(num_threads)
    threadpool_limits(limits=num_threads, user_api="blas")  # numpy: fusion, IVF coarse assignment


# ----------------------------------------------------------------------------- stage 1


class QueryFeatureActor:
    """Stage 1: query rows (name, camera) -> rows with local features and a global descriptor.

    The map's QueryEncoder (its networks load once per actor) or the precomputed sources
    encode the queries. An unreadable image becomes a row with `error` set (a failure record
    downstream), not a crashed job."""

    def __init__(self, encoder_ref: list, images_root: str, features: str | None,
                 global_descriptors: str | None, num_threads: int):
        import ray

        from ..pipeline.query_encoder import QueryEncoder
        from ..storage.codebook_file import read_global_descriptors
        from ..storage.feature_store import FeatureStore

        self.images_root = Path(images_root)
        # (FeatureConfig, GlobalConfig, fitted state) of the map's encoder, not the whole codebook
        self.encoder = QueryEncoder(*ray.get(encoder_ref[0]))
        self.store = FeatureStore(features) if features else None
        self.global_table = read_global_descriptors(global_descriptors).as_dict() if global_descriptors else None
        if self.store is None:
            self.encoder.local_extractor  # load the networks now, before the first batch
        if self.global_table is None:
            self.encoder.global_extractor
        _limit_threads(num_threads)

    def _needs_pixels(self) -> bool:
        return self.store is None or (self.global_table is None and self.encoder.needs_image_for_global())

    def __call__(self, batch):
        import pyarrow as pa

        from ..storage.images import read_image

        names = batch.column("name").to_pylist()
        cameras = batch.column("camera").to_pylist()
        images, errors, timings = {}, {}, {n: {} for n in names}
        if self._needs_pixels():
            for name in names:
                t = time.perf_counter()
                try:
                    images[name] = read_image(self.images_root / name)
                except FuseLocError as e:  # ImageReadError: this query fails, the job goes on
                    errors[name] = f"{type(e).__name__}: {e}"
                timings[name]["read"] = time.perf_counter() - t
        locals_ = {}
        if self.store is not None:
            locals_ = {n: self.store.get(n) for n in names}
        else:
            todo = [n for n in names if n in images]
            t = time.perf_counter()
            extracted = self.encoder.local_batch([images[n] for n in todo]) if todo else []
            for n, f in zip(todo, extracted):
                locals_[n] = _as_stored(f)
                timings[n]["extract"] = (time.perf_counter() - t) / len(todo)
        rows = {"name": [], "camera": [], "num_keypoints": [], "keypoints": [], "descriptors": [],
                "global": [], "error": [], "timings": []}
        for name, camera in zip(names, cameras):
            local, gdesc = locals_.get(name), None
            if name not in errors:
                t = time.perf_counter()
                if self.global_table is not None:
                    gdesc = self.global_table[name]
                else:
                    gdesc = self.encoder.global_(images.get(name), local)
                timings[name]["global"] = time.perf_counter() - t
            ok = local is not None and gdesc is not None
            rows["name"].append(name)
            rows["camera"].append(camera)
            rows["num_keypoints"].append(len(local) if ok else 0)
            rows["keypoints"].append(_to_bytes(local.keypoints) if ok else b"")
            rows["descriptors"].append(_to_bytes(local.descriptors) if ok else b"")
            rows["global"].append(_to_bytes(gdesc) if ok else b"")
            rows["error"].append(errors.get(name, ""))
            rows["timings"].append(json.dumps(timings[name]))
        schema = pa.schema([("name", pa.string()), ("camera", pa.string()), ("num_keypoints", pa.int64()),
                            ("keypoints", pa.binary()), ("descriptors", pa.binary()), ("global", pa.binary()),
                            ("error", pa.string()), ("timings", pa.string())])
        return pa.table(rows, schema=schema)


# ----------------------------------------------------------------------------- stage 2


class QueryLocalizerActor:
    """Stage 2: feature rows -> LocalizationResults, written as one records part per batch;
    returns (name, localized, part) rows. The codebook arrives as an object-store reference
    (one copy for every actor on a node); the FAISS index is built once, here."""

    def __init__(self, codebook_ref: list, localizer_config: LocalizerConfig, parts_dir: str, num_threads: int,
                 method: str = "fuseloc", hloc_config: HierarchicalConfig | None = None,
                 matcher_config: MatcherConfig | None = None):
        import dataclasses

        import ray

        from .localize_set import make_localizer

        codebook = ray.get(codebook_ref[0])  # wrapped in a list so Ray hands over the reference
        index_config = dataclasses.replace(localizer_config.index, num_threads=num_threads)
        self.method = method
        self.localizer = make_localizer(codebook, method, dataclasses.replace(localizer_config, index=index_config),
                                        hloc_config, matcher_config)
        self.dim = codebook.dim
        self.parts_dir = Path(parts_dir)
        _limit_threads(num_threads)

    def _localize(self, queries: list) -> dict:
        """(name, LocalFeatures, global `[G]`, camera, timings) per query -> results by name. The
        direct localizer fuses and searches the whole batch at once; hloc goes query by query
        (its 2D-2D matching is per retrieved image anyway)."""
        if self.method == "hloc":
            results = {}
            for name, local, gdesc, camera, timings in queries:
                r = self.localizer.localize_features(local, gdesc, camera, name)
                r.timings = {**timings, **r.timings}
                results[name] = r
            return results
        fused = []
        for name, local, gdesc, camera, timings in queries:
            q = self.localizer.fuse_query(local, gdesc, camera, name)
            q.timings = {**timings, **q.timings}
            fused.append(q)
        return {r.name: r for r in self.localizer.localize_fused(fused)} if fused else {}

    def __call__(self, batch):
        import pyarrow as pa

        from ..core.features import LocalFeatures
        from ..pipeline.localize import failure
        from ..storage.records import write_records

        t0 = time.perf_counter()
        rows = batch.to_pylist()
        queries, failed = [], {}
        for row in rows:
            name, timings = row["name"], json.loads(row["timings"])
            if row["error"]:
                failed[name] = failure(name, self.localizer.variant, row["error"], timings=timings)
                continue
            n = row["num_keypoints"]
            dim = len(row["descriptors"]) // (4 * n) if n else self.dim
            keypoints = _from_bytes(row["keypoints"], n, 2)
            descriptors = _from_bytes(row["descriptors"], n, dim)
            local = LocalFeatures(keypoints=keypoints, descriptors=descriptors, scores=np.zeros(n, np.float32),
                                  image_size=(0, 0))
            gdesc = np.frombuffer(row["global"], dtype=np.float32)
            queries.append((name, local, gdesc, _camera(row["camera"]), timings))
        results = self._localize(queries)
        results.update(failed)
        ordered = [results[row["name"]] for row in rows]
        share = (time.perf_counter() - t0) / len(ordered)
        for r in ordered:  # the batch's matching + pose time, shared by its queries
            r.timings["localize"] = share
        part = self.parts_dir / f"part-{_digest([r.name for r in ordered])}.parquet"
        write_records(ordered, part)
        return pa.table({"name": [r.name for r in ordered], "localized": [r.localized for r in ordered],
                         "part": [part.name] * len(ordered)})


# ----------------------------------------------------------------------------- driver


def _digest(names: list[str]) -> str:
    return hashlib.sha1("\n".join(names).encode()).hexdigest()[:16]


def codebook_fingerprint(codebook, localizer_config: LocalizerConfig, method: str = "fuseloc",
                         hloc_config: HierarchicalConfig | None = None, matcher_config: MatcherConfig | None = None) -> str:
    """Content hash of the map (points, descriptors, database globals, transforms, meta) and the
    localizer configuration (hloc's too, for method "hloc"): records of a run are valid for
    exactly this pair."""
    h = hashlib.sha256()
    for a in (codebook.point_ids, codebook.xyz, codebook.descriptors, codebook.db_global):
        h.update(np.ascontiguousarray(a).tobytes())
    for state in (codebook.truncation_state, codebook.global_state):
        for k in sorted(state):
            h.update(k.encode())
            h.update(np.ascontiguousarray(state[k]).tobytes())
    h.update(json.dumps(codebook.meta, sort_keys=True, default=str).encode())
    h.update(json.dumps(asdict(localizer_config), sort_keys=True, default=str).encode())
    if method != "fuseloc":
        h.update(json.dumps([method, asdict(hloc_config or HierarchicalConfig()),
                             asdict(matcher_config or MatcherConfig())], sort_keys=True, default=str).encode())
    return h.hexdigest()


def done_names(parts_dir: str | Path) -> set[str]:
    """Query names that already have a record in the part files of `parts_dir`."""
    import pyarrow.parquet as pq

    from ..core.errors import FormatError

    done = set()
    for part in sorted(Path(parts_dir).glob(PART_GLOB)):
        try:
            done.update(pq.read_table(part, columns=["name"]).column("name").to_pylist())
        except Exception as e:  # noqa: BLE001 (pyarrow raises several types for a bad file)
            raise FormatError(part, None, f"unreadable records part ({e}); delete it to recompute its queries") from None
    return done


def merge_parts(parts_dir: str | Path, names: list[str]) -> list:
    """The records of `names` (in that order) from the part files; each name exactly once."""
    from ..storage.records import read_records

    found = {}
    for part in sorted(Path(parts_dir).glob(PART_GLOB)):
        for r in read_records(part):
            found.setdefault(r.name, r)  # a name twice (two concurrent runs): the same inputs, keep one
    missing = [n for n in names if n not in found]
    if missing:
        raise FuseLocError(f"{len(missing)} queries have no record in {parts_dir} after the run: {missing[:5]}")
    return [found[n] for n in names]


def _check_run(out_dir: Path, fingerprint: str, resume: bool) -> Path:
    """Prepare `out_dir/parts`; refuse to resume over records of another map or config."""
    parts = out_dir / PARTS_DIR
    batch_json = out_dir / BATCH_NAME
    if not resume:
        for p in parts.glob(PART_GLOB):
            p.unlink()
    elif any(parts.glob(PART_GLOB)):  # records without a readable fingerprint are not trusted either
        try:
            previous = json.loads(batch_json.read_text()).get("fingerprint")
        except (OSError, ValueError, AttributeError):
            previous = None
        if previous != fingerprint:
            raise FuseLocError(f"{out_dir} holds records of another codebook or localizer configuration "
                               f"(fingerprint {str(previous)[:12]}, this run {fingerprint[:12]}): use another "
                               "output folder or resume=False (--no-resume) to discard them")
    parts.mkdir(parents=True, exist_ok=True)
    return parts


def _write_json(obj, path: Path) -> Path:
    from ..storage.atomic import write_text_atomic

    return write_text_atomic(path, json.dumps(obj, indent=2, default=str) + "\n")


def _check_precomputed(config: BatchConfig, names: list[str], dim: int, global_dim: int) -> None:
    """Fail before starting Ray when a precomputed source lacks queries or has the wrong shape."""
    from ..storage.codebook_file import read_global_descriptors
    from ..storage.feature_store import FeatureStore, MissingFeaturesError

    if config.features is not None:
        store = FeatureStore(config.features)
        missing = [n for n in names if n not in store]
        if missing:
            raise MissingFeaturesError(f"{len(missing)} queries have no features in {store.root}: {missing[:5]}")
        if names and store.get(names[0]).dim != dim:
            raise ConfigError(f"features in {store.root} have dimension {store.get(names[0]).dim}, "
                              f"the codebook {dim} (another local feature?)")
    if config.global_descriptors is not None:
        g = read_global_descriptors(config.global_descriptors)
        missing = sorted(set(names) - set(g.names))
        if missing:
            raise MissingFeaturesError(f"{len(missing)} queries have no global descriptor in "
                                       f"{config.global_descriptors}: {missing[:5]}")
        if g.descriptors.shape[1] != global_dim:
            raise ConfigError(f"global descriptors in {config.global_descriptors} have dimension "
                              f"{g.descriptors.shape[1]}, the codebook expects {global_dim}")


def localize_batch(manifest, codebook: str | Path, config: BatchConfig | str, out_dir: str | Path, *,
                     address: str | None = None, resume: bool = True) -> Path:
    """Localize the manifest's queries against `codebook` (a store folder or a .npz) on Ray and
    score them. Returns `out_dir/summary.json` (the evaluation) when the manifest has ground
    truth, else `out_dir/batch.json` (run statistics). `address`: a Ray cluster (None: the
    current session, `$RAY_ADDRESS`, or a new local one; see `jobs.ray_runtime.init_ray`).
    With `resume`, queries whose records exist in `out_dir/parts` are not recomputed."""
    import ray
    from ray.data import ActorPoolStrategy
    from tqdm import tqdm

    from ..pipeline.codebook import codebook_fuser
    from ..pipeline.query_encoder import QueryEncoder
    from ..storage.codebooks import open_codebook
    from ..storage.poses import write_poses
    from ..storage.queries import read_query_list
    from ..storage.records import write_records
    from .evaluate_cli import evaluate_files
    from .localize_set import _manifest, check_hloc_codebook, localization_label, records_path
    from .ray_runtime import init_ray

    if isinstance(config, str):
        config = batch_preset(config)
    m = _manifest(manifest)
    if m.queries is None:
        raise FuseLocError(f"dataset {m.name} ({m.source}) has no query list")
    version, book = open_codebook(codebook, config.version)
    encoder = QueryEncoder.from_codebook(book)  # ConfigError here, not in an actor
    fuser = codebook_fuser(book)
    needs_db_global = config.method == "hloc" or config.localizer.variant == "heavy"
    if needs_db_global and len(book.db_global) == 0:  # fail here, not in an actor
        raise ShapeError(f"{config.method if config.method == 'hloc' else 'heavy variant'}: codebook {codebook} "
                         "holds no database global descriptors")
    if config.method == "hloc":
        check_hloc_codebook(book)  # ConfigError here, not in an actor (which loads the model itself)
    label = config.label or localization_label(config.method, config.localizer, config.hloc, config.matcher)
    queries = read_query_list(m.queries)
    names = [q.name for q in queries]
    _check_precomputed(config, names, book.dim, fuser.truncation.in_dim)

    out_dir = Path(out_dir)
    fingerprint = codebook_fingerprint(book, config.localizer, config.method, config.hloc, config.matcher)
    parts = _check_run(out_dir, fingerprint, resume)
    done = done_names(parts)
    todo = [q for q in queries if q.name not in done]
    stats = {"fingerprint": fingerprint, "manifest": str(m.source), "codebook": str(codebook), "version": version,
             "label": label, "config": asdict(config), "num_queries": len(queries),
             "resumed": len(queries) - len(todo), "computed": len(todo)}
    _write_json(stats, out_dir / BATCH_NAME)
    logger.info("batch %s: %d queries, %d already have records, %d to localize", label, len(queries),
                len(queries) - len(todo), len(todo))

    seconds = 0.0
    if todo:
        init_ray(address=address)
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False  # our own bar below counts queries
        book_ref = ray.put(book)
        ds = ray.data.from_items([{"name": q.name, "camera": _camera_json(q.camera)} for q in todo],
                                 override_num_blocks=max(1, -(-len(todo) // config.batch_size)))
        ds = ds.map_batches(
            QueryFeatureActor, batch_size=config.batch_size, batch_format="pyarrow",
            compute=ActorPoolStrategy(size=config.extract_actors), num_cpus=config.extract_cpus,
            fn_constructor_kwargs=dict(
                encoder_ref=[ray.put((encoder.feature, encoder.global_config, encoder.global_state))],
                images_root=str(m.images),
                features=None if config.features is None else str(Path(config.features).resolve()),
                global_descriptors=None if config.global_descriptors is None else str(Path(config.global_descriptors).resolve()),
                num_threads=config.num_threads))
        ds = ds.map_batches(
            QueryLocalizerActor, batch_size=config.batch_size, batch_format="pyarrow",
            compute=ActorPoolStrategy(size=config.match_actors), num_cpus=config.match_cpus,
            fn_constructor_kwargs=dict(codebook_ref=[book_ref], localizer_config=config.localizer,
                                       parts_dir=str(parts.resolve()), num_threads=config.num_threads,
                                       method=config.method, hloc_config=config.hloc,
                                       matcher_config=config.matcher))
        t = time.perf_counter()
        localized, first = 0, None
        with tqdm(total=len(todo), desc=f"batch localize ({label})", unit="query") as bar:
            for out in ds.iter_batches(batch_size=None, batch_format="pyarrow"):
                localized += sum(out.column("localized").to_pylist())
                bar.update(out.num_rows)
                if first is None:  # start-up latency: actors, models, index, one batch
                    first = (time.perf_counter() - t, out.num_rows)
        seconds = time.perf_counter() - t
        stats.update(first_batch_s=first[0])
        del book_ref
        logger.info("batch %s: %d/%d localized in %.1f s (%.2f queries/s, actors included)", label, localized,
                    len(todo), seconds, len(todo) / max(seconds, 1e-9))

    records = merge_parts(parts, names)
    results_path = write_poses({r.name: r.cam_from_world for r in records}, out_dir / f"results-{label}.txt")
    rec_path = write_records(records, records_path(results_path))
    stats.update(seconds=seconds, queries_per_s=len(todo) / seconds if seconds > 0 else None,
                 localized=sum(r.localized for r in records), results=str(results_path), records=str(rec_path))
    batch_json = _write_json(stats, out_dir / BATCH_NAME)
    if m.ground_truth is None:
        logger.warning("dataset %s has no ground truth: results not evaluated", m.name)
        return batch_json
    return evaluate_files(results_path, m.ground_truth, out_dir, records_path=rec_path,
                          model_path=m.model if config.plots else None, label=f"{label} (batch)", plots=config.plots)
