"""FUSELOC against local-only matching and hierarchical localization, on Strecha and the city.

    .venv/bin/python -m bench.fuseloc_benchmark --datasets strecha strecha-hard --out outputs/bench
    .venv/bin/python -m bench.fuseloc_benchmark --datasets city-small --out outputs/bench
    .venv/bin/python -m bench.fuseloc_benchmark --datasets strecha strecha-hard city-small --out outputs/bench --docs docs/benchmark.md

Datasets: `strecha` (the three Strecha scenes merged into one map, i % 3 == 1 queries),
`strecha-hard` (same queries, only i % 3 == 0 in the database: the harder split),
`city-small` (the embedded city, `fuseloc scene make --preset small --seed 0 outputs/city-small`,
rendered here when missing; the queries of 4 of its 8 conditions, `CITY_CONDITIONS`, and a
smaller fusion sweep, `CITY_FUSIONS`, to fit a shared 2-core machine). Per dataset the map (triangulated from the
known poses), local features and global descriptors are computed once, in `OUT/<dataset>/`;
each fusion configuration then costs one codebook build and one localization per variant.
Every stage reuses what is on disk (results too), so a second invocation only re-reads them:
run the datasets one by one, then once more with all of them and `--docs` to write the page.

Configurations: vanilla (lambda = 1), light and heavy at several lambdas with the paper's
formula, with the truncated global rescaled to unit norm (`gunit`), and with the fused
descriptors L2-normalised (`nafter`), plus the hierarchical baseline (top-10 retrieval by the
same global descriptor, mutual-NN 2D-2D matching, PnP). All methods share one RANSAC-PnP setup.

Reported: recall at (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg); median errors (failures
count as infinite); queries per second of matching + pose (extraction excluded; this 2-core
machine is shared, so rates are indicative only); memory that localization must hold: the
codebook (fp16 descriptors + fp64 xyz; heavy adds the fp32 database global descriptors) vs
hloc (database local descriptors at fp16, keypoints at fp32, fp32 global descriptors), and per
query condition (city) the recall at the three thresholds.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench.common import ROOT, STRECHA
from fuseloc.jobs.localize_set import (
    FEATURES_DIR,
    PipelineConfig,
    build_codebook_stage,
    extract_global,
    extract_local,
    global_path,
    localize_queries,
    map_model,
    pipeline_preset,
    records_path,
)
from fuseloc.pipeline.covisibility import CovisibilityFilterConfig, PointVisibility
from fuseloc.pipeline.evaluation import (
    Evaluation,
    evaluate,
    format_pose_error,
    threshold_label,
)
from fuseloc.pipeline.features import FEATURES
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.index import IndexConfig
from fuseloc.pipeline.localize import LocalizerConfig
from fuseloc.pipeline.matchers import LIGHTGLUE_WEIGHTS
from fuseloc.pipeline.pose import PoseConfig

logger = logging.getLogger("fuseloc_benchmark")

STRECHA_SCENES = ("fountain-P11", "entry-P10", "Herz-Jesus-P25")
#: benchmark scenes (issue 17): the `small-bench` preset, queries that see mapped structure
BENCH_SCENES = {"small-bench": 0, "small-bench-s1": 1}
DATASETS = ("strecha", "strecha-hard", "city-small", "city-small-s1", *BENCH_SCENES)
#: rendered city datasets -> scene seed (the scene is rendered into outputs/<name> on first use)
CITY_SEEDS = {"city-small": 0, "city-small-s1": 1}

# One pose setup for every method. 10k iterations at most: with ~10 % inliers PoseLib otherwise
# runs up to 100k iterations (~1-2 s a query here), and the sweep has ~20 localizations.
POSE = PoseConfig(max_reproj_error=8.0, max_iterations=10_000)
# Exact search: the recall tables compare fusions, not indexes (bench/index_localization.py does that).
INDEX = IndexConfig(kind="flat")
COVIS_TOP = 10
# SIFT: ALIKED costs 5-10x more CPU per image on this shared machine (city: ~500 images).
FEATURE = dict(name="sift", max_keypoints=1024, resize_max=1024)

#: (label, fusion) for the sweep; vanilla first (its codebook also serves the hloc baseline)
FUSIONS: list[tuple[str, FusionConfig]] = [
    ("vanilla", FusionConfig(lambda_=1.0)),
    *[(f"paper l{l:g}", FusionConfig(lambda_=l)) for l in (0.3, 0.5, 0.7)],
    *[(f"unit l{l:g}", FusionConfig(lambda_=l, global_scale="unit")) for l in (0.5, 0.7, 0.9)],
    *[(f"unit+norm l{l:g}", FusionConfig(lambda_=l, global_scale="unit", normalize="after")) for l in (0.5, 0.7)],
    ("norm l0.5", FusionConfig(lambda_=0.5, normalize="after")),
]
#: the city's sweep is a subset, on 4 of its 8 query conditions (96 of 192 query images): a
#: shared 2-core machine spends ~4 s per image on SIFT alone at this load
CITY_FUSIONS = ("vanilla", "paper l0.5", "unit l0.5", "unit l0.7", "norm l0.5")
CITY_CONDITIONS = ("day", "underexposed", "blur", "night")
#: fusions also run with the covisibility vote before RANSAC (pipeline.covisibility)
COVIS_FUSIONS = ("vanilla", "paper l0.5", "unit l0.7")
COVIS = CovisibilityFilterConfig(top_images=COVIS_TOP)


@dataclass
class Row:
    method: str
    evaluation: Evaluation
    qps: float
    memory_bytes: int
    conditions: dict[str, tuple[float, ...]]


# ----------------------------------------------------------------------------- datasets


def _strecha(out: Path, hard: bool) -> Path:
    """The three scenes in one map; `hard`: database i % 3 == 0 only (i % 3 == 2 dropped)."""
    import pycolmap

    from fuseloc.storage.colmap import add_posed_image, read_model, write_model
    from fuseloc.storage.manifest import load_manifest, save_manifest
    from fuseloc.storage.strecha import import_strecha

    folder = out / "data"
    manifest = folder / "dataset.json"
    if manifest.is_file():
        return manifest
    path = import_strecha([STRECHA / s for s in STRECHA_SCENES], folder)
    if not hard:
        return path
    full = read_model(folder / "model")
    rec = pycolmap.Reconstruction()
    for image in sorted(full.images.values(), key=lambda im: im.name):
        if int(Path(image.name).stem) % 3 == 0:
            add_posed_image(rec, image.name, full.cameras[image.camera_id], image.cam_from_world())
    write_model(rec, folder / "model-hard")
    m = load_manifest(path)
    return save_manifest(replace(m.resolve(), model=(folder / "model-hard").resolve(), name=m.name + "-hard"), manifest)


def _city_subset(manifest: Path, folder: Path, conditions) -> Path:
    """The rendered city with the queries of `conditions` only (same images, map and poses)."""
    from fuseloc.storage.manifest import load_manifest, save_manifest
    from fuseloc.storage.poses import read_poses, write_poses
    from fuseloc.storage.queries import read_query_list, write_query_list

    if (folder / "dataset.json").is_file():
        return folder / "dataset.json"
    m = load_manifest(manifest).check().resolve()
    queries = [q for q in read_query_list(m.queries) if condition_of(q.name) in conditions]
    gt = read_poses(m.ground_truth)
    subset = replace(m, name=m.name + "-" + "+".join(conditions),
                     queries=write_query_list(queries, folder / "queries.txt").resolve(),
                     ground_truth=write_poses({q.name: gt[q.name] for q in queries}, folder / "queries_gt.txt").resolve())
    return save_manifest(subset, folder / "dataset.json")


def bench_scene(name: str) -> Path:
    """The rendered folder of a benchmark scene (rendered on first use: ~2 min on 2 cores)."""
    scene = ROOT / "outputs" / "bench-scenes" / f"small-bench-s{BENCH_SCENES[name]}"
    if not (scene / "dataset.json").is_file():
        from fuseloc.pipeline.scene import make_scene

        make_scene(scene, preset="small-bench", seed=BENCH_SCENES[name])
    return scene


def dataset_manifest(name: str, out: Path) -> Path:
    if name in BENCH_SCENES:
        return bench_scene(name) / "dataset.json"
    if name in ("strecha", "strecha-hard"):
        return _strecha(out, hard=name == "strecha-hard")
    if name in CITY_SEEDS:
        scene = ROOT / "outputs" / name
        if not (scene / "dataset.json").is_file():
            from fuseloc.pipeline.scene import make_scene

            make_scene(scene, preset="small", seed=CITY_SEEDS[name])
        return _city_subset(scene / "dataset.json", out / "data", CITY_CONDITIONS)
    raise SystemExit(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")


# ----------------------------------------------------------------------------- measurements


def hloc_memory_bytes(model_path: Path, store_root: Path, db_globals: np.ndarray) -> int:
    """What hloc holds for localization: every database keypoint (fp32 x, y) and descriptor
    (fp16, as hloc stores them), the global descriptors (fp32)."""
    from fuseloc.storage.colmap import read_model
    from fuseloc.storage.feature_store import FeatureStore

    store = FeatureStore(store_root)
    total = db_globals.astype(np.float32).nbytes
    for image in read_model(model_path).images.values():
        f = store.get(image.name)
        total += len(f) * (2 * 4 + f.dim * 2)
    return total


def codebook_memory_bytes(codebook, heavy: bool) -> int:
    n = codebook.descriptors.nbytes + codebook.xyz.nbytes
    return n + (codebook.db_global.nbytes if heavy else 0)


def condition_of(name: str) -> str:
    parts = name.split("/")
    return parts[1] if len(parts) > 2 and parts[0] == "query" else "all"


def per_condition(e: Evaluation) -> dict[str, tuple[float, ...]]:
    conds = sorted({condition_of(n) for n in e.names})
    out = {}
    for c in conds:
        idx = [i for i, n in enumerate(e.names) if condition_of(n) == c]
        t, r = e.translation_errors_m[idx], e.rotation_errors_deg[idx]
        out[c] = tuple(100.0 * float(np.mean((t <= tt) & (r <= rr))) for tt, rr in e.thresholds)
    return out


def _score(manifest, results: Path) -> tuple[Evaluation, float]:
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.records import read_records

    m = load_manifest(manifest).resolve()
    records = read_records(records_path(results))
    e = evaluate(read_poses(results), read_poses(m.ground_truth), records=records)
    seconds = sum(r.timings["localize"] for r in records)
    return e, len(records) / max(seconds, 1e-9)


@dataclass(frozen=True)
class BenchDataset:
    """One dataset's cached inputs under out_root/name: manifest, map, database features and
    globals, and the pipeline configuration they were made with."""

    name: str
    out: Path
    manifest: Path
    base: PipelineConfig
    model: Path
    features: Path
    db_globals: Path


def prepare_dataset(name: str, out_root: Path) -> BenchDataset:
    """The map, database features and globals of `name` (each stage reused from disk when done)."""
    out = out_root / name
    out.mkdir(parents=True, exist_ok=True)
    if name == "strecha-hard":  # same images as `strecha`: share its feature store
        (out_root / "strecha" / FEATURES_DIR).mkdir(parents=True, exist_ok=True)
        link = out / FEATURES_DIR
        if not link.exists():
            link.symlink_to((out_root / "strecha" / FEATURES_DIR).resolve(), target_is_directory=True)
    manifest = dataset_manifest(name, out)
    base: PipelineConfig = pipeline_preset("vanilla").with_feature(**FEATURE)
    features = out / FEATURES_DIR
    t = time.perf_counter()
    model = map_model(manifest, base, out)
    extract_local(manifest, base.feature, features, "db")
    db_globals = extract_global(manifest, base.global_descriptor, out, "db", features)
    logger.info("%s: map, features and globals ready in %.0f s", name, time.perf_counter() - t)
    return BenchDataset(name, out, manifest, base, model, features, db_globals)


def write_with_notes(path: Path, text: str) -> Path:
    """Write generated `text` to `path`, keeping the hand-written findings below NOTES_MARKER."""
    old = path.read_text(encoding="utf-8") if path.is_file() else ""
    notes = old[old.index(NOTES_MARKER):] if NOTES_MARKER in old else NOTES_MARKER + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n" + notes, encoding="utf-8")
    return path


def run_dataset(name: str, out_root: Path) -> list[Row]:
    from fuseloc.storage.codebook_file import load_codebook, read_global_descriptors

    ds = prepare_dataset(name, out_root)
    out, manifest, base, model, features, db_globals = ds.out, ds.manifest, ds.base, ds.model, ds.features, ds.db_globals

    rows: list[Row] = []
    vanilla_codebook = None
    visibility_bytes = 0  # the same for every fusion: the codebooks share the map's points
    fusions = [(l, f) for l, f in FUSIONS if not name.startswith("city") or l in CITY_FUSIONS]
    for label, fusion in fusions:
        codebook_file = build_codebook_stage(model, base.feature, features, db_globals, fusion, out)
        codebook = load_codebook(codebook_file)
        vanilla_codebook = vanilla_codebook or codebook_file
        variants = ("light",) if fusion.lambda_ == 1.0 else ("light", "heavy")
        for variant, covis in [(v, None) for v in variants] + [(v, COVIS) for v in variants if label in COVIS_FUSIONS]:
            suffix = "" if covis is None else f"-covis{covis.top_images}"
            run_dir = out / f"{variant}{suffix}-{fusion.tag}"
            results = run_dir / f"results-{variant}.txt"
            if not records_path(results).is_file():
                config = LocalizerConfig(variant=variant, pose=POSE, index=INDEX, covisibility=covis)
                localize_queries(manifest, codebook_file, config, run_dir, feature_dir=features, global_dir=out,
                                 label=variant)
            e, qps = _score(manifest, results)
            method = (label if fusion.lambda_ == 1.0 else f"{variant} {label}") + (" +covis" if covis else "")
            memory = codebook_memory_bytes(codebook, variant == "heavy")
            if covis is not None:  # the point-to-image incidence the vote reads (one map: read once)
                visibility_bytes = visibility_bytes or PointVisibility.from_model(model, codebook).nbytes
                memory += visibility_bytes
            rows.append(Row(method, e, qps, memory, per_condition(e)))
            logger.info("%s %s: recall %s", name, method, [f"{x:.1f}" for x in e.recall_percent])
            (out / "partial.md").write_text(format_rows(rows) + "\n")  # interim numbers while the sweep runs

    run_dir = out / "hloc-top10-mnn"
    results = run_dir / "results-hloc-top10-mnn.txt"
    if not records_path(results).is_file():
        localize_queries(manifest, vanilla_codebook, None, run_dir, "hloc", feature_dir=features, global_dir=out,
                         hloc_config=replace(base.hloc, pose=POSE), matcher_config=base.matcher)
    e, qps = _score(manifest, results)
    memory = hloc_memory_bytes(model, features / base.feature.tag, read_global_descriptors(db_globals).descriptors)
    rows.append(Row("hloc (top-10, MNN)", e, qps, memory, per_condition(e)))
    return rows


# ----------------------------------------------------------------------------- benchmark scenes
#
# The `small-bench` scenes (issue 17): every method with the project's defaults (aliked-n16
# features, VLAD over them, the presets' fusion, localizer, verification and RANSAC), all four
# conditions of 110 query poses, 95 % bootstrap intervals on every cell. Stages, each cached on
# disk (an interrupted run resumes where it stopped): features (per image), map, globals,
# codebooks, one localization per method, the oracle run, the LightGlue subset, the diagnosis.

#: (label, pipeline preset) of the methods on the benchmark scenes
BENCH_METHODS = (("local-only", "vanilla"), ("fuseloc-light", "fuseloc-light"),
                 ("fuseloc-heavy", "fuseloc-heavy"), ("hloc", "hloc"))
ORACLE = "heavy, oracle retrieval"
LIGHTGLUE = "hloc, LightGlue"
#: LightGlue matches ten pairs per query on the CPU (~1-2 s a pair on the shared machine): it runs
#: on a fixed subset, the first LIGHTGLUE_POSES query poses under every condition
LIGHTGLUE_POSES = 25
#: methods whose lost queries are diagnosed (bench/query_diagnosis.py)
DIAGNOSED = ("local-only", "fuseloc-light", "fuseloc-heavy", ORACLE)


def pose_of(name: str) -> str:
    """The query pose of a query image (`query/night/q0007.png` -> `q0007.png`): the conditions of
    a pose share it, and the bootstrap resamples poses."""
    return Path(name).name


@dataclass
class BenchResult:
    method: str
    evaluation: Evaluation
    records: list
    subset: bool = False  # run on the LightGlue subset only


def _subset_manifest(manifest: Path, folder: Path, keep) -> Path:
    """The dataset with the queries whose name passes `keep` (same images, map and poses)."""
    from fuseloc.storage.manifest import load_manifest, save_manifest
    from fuseloc.storage.poses import read_poses, write_poses
    from fuseloc.storage.queries import read_query_list, write_query_list

    if (folder / "dataset.json").is_file():
        return folder / "dataset.json"
    folder.mkdir(parents=True, exist_ok=True)
    m = load_manifest(manifest).check().resolve()
    queries = [q for q in read_query_list(m.queries) if keep(q.name)]
    gt = read_poses(m.ground_truth)
    subset = replace(m, name=m.name + "-subset",
                     queries=write_query_list(queries, folder / "queries.txt").resolve(),
                     ground_truth=write_poses({q.name: gt[q.name] for q in queries}, folder / "queries_gt.txt").resolve())
    return save_manifest(subset, folder / "dataset.json")


def lightglue_subset(name: str) -> bool:
    return int(pose_of(name)[1:5]) < LIGHTGLUE_POSES


def _evaluation(manifest: Path, results: Path) -> tuple[Evaluation, list]:
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.records import read_records

    records = read_records(records_path(results))
    gt = read_poses(load_manifest(manifest).resolve().ground_truth)
    return evaluate(read_poses(results), gt, records=records), records


def _oracle_run(ds: BenchDataset, codebook_file: Path, config: LocalizerConfig, run_dir: Path) -> Path:
    """Heavy with oracle retrieval (bench/oracle_retrieval.py): every query fused with the
    global descriptor of its true nearest database view; records like localize_queries'."""
    from bench.oracle_retrieval import centre_and_axis, database_poses, oracle_images
    from fuseloc.jobs.localize_set import encode_queries, make_localizer
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses, write_poses
    from fuseloc.storage.queries import read_query_list
    from fuseloc.storage.records import write_records

    results = run_dir / "results-heavy-oracle.txt"
    if records_path(results).is_file():
        return results
    m = load_manifest(ds.manifest).resolve()
    book = load_codebook(codebook_file)
    queries = read_query_list(m.queries)
    gt = read_poses(m.ground_truth)
    qlocal, _ = encode_queries(QueryEncoder.from_codebook(book), m.images, [q.name for q in queries], ds.features, ds.out)
    db_c, db_a = database_poses(book)
    qc, qa = (np.array(x) for x in zip(*(centre_and_axis(gt[q.name]) for q in queries)))
    oracle, fallbacks = oracle_images(qc, qa, db_c, db_a)
    logger.info("%s oracle: %d fallback(s) to the nearest centre", ds.name, fallbacks)
    localizer = make_localizer(book, "fuseloc", config.for_variant("light"))
    out = []
    for i, q in enumerate(queries):
        t = time.perf_counter()
        r = localizer.localize_features(qlocal[q.name], book.db_global[oracle[i]], q.camera, q.name)
        r.timings["localize"] = time.perf_counter() - t
        r.info["oracle"] = str(book.db_image_names[oracle[i]])
        out.append(r)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_poses({r.name: r.cam_from_world for r in out}, results)
    write_records(out, records_path(results))
    return results


def _db_digest(scene: Path) -> str:
    """One hash of a scene's database images (names and bytes)."""
    import hashlib

    h = hashlib.sha256()
    for p in sorted((scene / "images" / "db").glob("*.png")):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def small_scene(name: str) -> Path:
    """The `small` scene of a benchmark scene's seed (rendered already: outputs/city-small*)."""
    seed = BENCH_SCENES[name]
    return ROOT / "outputs" / ("city-small" if seed == 0 else f"city-small-s{seed}")


def _reuse_small(name: str, out: Path, base: PipelineConfig) -> None:
    """`small-bench` renders the same database images as `small` for a seed (same layout and
    database drive; checked by hash): the database features, VLAD and map the SIFT sweep left in
    outputs/bench/<city-small>/ are copied in (read only there; the database entries only, the
    old query names are other images) instead of recomputed, ~25 min of CPU per seed."""
    import shutil

    old = ROOT / "outputs" / "bench" / small_scene(name).name
    tag = base.feature.tag
    pieces = [(old / FEATURES_DIR / tag / "db", out / FEATURES_DIR / tag / "db"),
              (old / f"map-{tag}-{base.matcher.name}", out / f"map-{tag}-{base.matcher.name}"),
              (global_path(old, base.global_descriptor, "db"), global_path(out, base.global_descriptor, "db"))]
    if all(dst.exists() for _, dst in pieces) or not all(src.exists() for src, _ in pieces):
        return
    if _db_digest(small_scene(name)) != _db_digest(bench_scene(name)):
        logger.warning("%s: database images differ from %s: nothing reused", name, small_scene(name))
        return
    # the features must be today's extractor's: re-extract one database image and compare
    from fuseloc.pipeline.features.registry import get_extractor
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.images import read_image

    first = sorted((bench_scene(name) / "images" / "db").glob("*.png"))[0]
    fresh = get_extractor(base.feature).extract(read_image(first))
    cached = FeatureStore(old / FEATURES_DIR / tag).get(f"db/{first.name}")
    if len(fresh) != len(cached) or not np.allclose(fresh.keypoints, cached.keypoints, atol=1e-3):
        logger.warning("%s: the cached %s features differ from a fresh extraction: nothing reused", name, tag)
        return
    for src, dst in pieces:
        if dst.exists():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
        logger.info("%s: reused %s (same database images as %s)", name, src, small_scene(name).name)


def bench_out(name: str, out_root: Path, feature: dict | None) -> Path:
    """OUT/<scene>/<feature tag>: one folder of stages per scene and local feature."""
    return out_root / name / bench_config("vanilla", feature).feature.tag


def bench_map(name: str, out_root: Path, feature: dict | None) -> Path:
    base = bench_config("vanilla", feature)
    return bench_out(name, out_root, feature) / f"map-{base.feature.tag}-{base.matcher.name}" / "model"


def bench_feature(name: str) -> dict | None:
    """`--bench-feature`: None for the project default, else the feature overrides (every
    feature at the sweep's 1024 keypoints and 1024 px, so sift is the sweep's own FEATURE)."""
    if name == "default":
        return None
    return {**FEATURE, "name": name}


def has_lightglue(feature: dict | None) -> bool:
    """Whether the LightGlue reference can run with `feature` (LightGlue has weights for it)."""
    return bench_config("hloc", feature).feature.name in LIGHTGLUE_WEIGHTS


def bench_config(preset: str, feature: dict | None) -> PipelineConfig:
    """A pipeline preset, with `feature` overrides (None: the preset's own, the project default)."""
    config = pipeline_preset(preset)
    return config.with_feature(**feature) if feature else config


def _merge_parts(run_dir: Path, label: str) -> None:
    """One results/records pair from the parts `--part K/N` left in run_dir/partKofN/ (when all
    N are there and the whole run is not)."""
    from fuseloc.storage.poses import read_poses, write_poses
    from fuseloc.storage.records import read_records, write_records

    res = run_dir / f"results-{label}.txt"
    parts = sorted(run_dir.glob("part*of*"))
    if records_path(res).is_file() or not parts:
        return
    n = int(parts[0].name.split("of")[1])
    files = [run_dir / f"part{k}of{n}" / f"results-{label}.txt" for k in range(n)]
    if not all(records_path(f).is_file() for f in files):
        return
    poses, records = {}, []
    for f in files:
        poses.update(read_poses(f))
        records += read_records(records_path(f))
    write_poses(poses, res)
    write_records(sorted(records, key=lambda r: r.name), records_path(res))
    logger.info("%s: merged %d parts", run_dir, n)


def run_folder(label: str, fusion: FusionConfig) -> str:
    """A method's run folder under the scene's stages: its label, and for a fused codebook the
    fusion's tag too (`fuseloc-heavy-fuse-l0.7-pcaw-gunit`), so a run made with another default
    is never read back as this one's."""
    return label if fusion.lambda_ == 1.0 else f"{label}-{fusion.tag}"


def prepare_bench_scene(name: str, out_root: Path, feature: dict | None = None) -> BenchDataset:
    """A benchmark scene's features (database and queries), map and database globals with local
    features `feature` (None: the default), each stage reused from disk when done."""
    out = bench_out(name, out_root, feature)
    out.mkdir(parents=True, exist_ok=True)
    manifest = dataset_manifest(name, out)
    base = bench_config("vanilla", feature)
    features = out / FEATURES_DIR
    _reuse_small(name, out, base)
    t = time.perf_counter()
    extract_local(manifest, base.feature, features, "db")
    extract_local(manifest, base.feature, features, "queries")  # resumable: one image at a time
    model = map_model(manifest, base, out)
    db_globals = extract_global(manifest, base.global_descriptor, out, "db", features)
    logger.info("%s: features, map and globals ready in %.0f s", name, time.perf_counter() - t)
    return BenchDataset(name, out, manifest, base, model, features, db_globals)


def run_bench_scene(name: str, out_root: Path, feature: dict | None = None,
                    lightglue: bool = True, only: str | None = None,
                    part: tuple[int, int] | None = None, diagnose: bool = True,
                    cached_only: bool = False) -> tuple[list[BenchResult], dict]:
    """Every method of BENCH_METHODS, the oracle and (`lightglue`) the LightGlue
    subset on one benchmark scene, with local features `feature` (None: the default); returns
    the results and the diagnosis ({method: {query: cause}}). `only`: run that one method's
    stage and stop (the stages are files: methods run side by side in separate processes, a
    last invocation without `only` reads them all)."""
    import json

    ds = prepare_bench_scene(name, out_root, feature)
    out, manifest, base, model, features, db_globals = ds.out, ds.manifest, ds.base, ds.model, ds.features, ds.db_globals

    results, files = [], {}
    for label, preset in BENCH_METHODS:
        config = bench_config(preset, feature)
        if (config.feature, config.global_descriptor) != (base.feature, base.global_descriptor):
            raise SystemExit(f"preset {preset} uses other features than the benchmark's defaults")
        codebook = build_codebook_stage(model, config.feature, features, db_globals, config.fusion, out)
        files[label] = (codebook, config)
        run_dir = out / run_folder(label, config.fusion)
        res = run_dir / f"results-{label}.txt"
        if only is not None and only != label:
            continue
        if part is not None and not records_path(res).is_file():  # one share of the query poses
            k, n = part
            sub = _subset_manifest(manifest, run_dir / f"part{k}of{n}" / "data",
                                   lambda q: int(pose_of(q)[1:5]) % n == k)
            localize_queries(sub, codebook, config.localizer, run_dir / f"part{k}of{n}", config.method,
                             feature_dir=features, global_dir=out, hloc_config=config.hloc,
                             matcher_config=config.matcher, label=label)
            return results, {}
        _merge_parts(run_dir, label)
        if cached_only and not records_path(res).is_file():
            logger.warning("%s %s: not run yet, left out (--cached-only)", name, label)
            continue
        if not records_path(res).is_file():
            localize_queries(manifest, codebook, config.localizer, run_dir, config.method, feature_dir=features,
                             global_dir=out, hloc_config=config.hloc, matcher_config=config.matcher, label=label)
        results.append(BenchResult(label, *_evaluation(manifest, res)))
        logger.info("%s %s: recall %s", name, label, [f"{x:.1f}" for x in results[-1].evaluation.recall_percent])

    if only is not None and only != ORACLE:
        return results, {}
    codebook, config = files["fuseloc-heavy"]
    oracle_dir = out / run_folder("heavy-oracle", config.fusion)
    res = oracle_dir / "results-heavy-oracle.txt"
    if not (cached_only and not records_path(res).is_file()):
        res = _oracle_run(ds, codebook, config.localizer, oracle_dir)
        if only is not None:
            return results, {}
        results.append(BenchResult(ORACLE, *_evaluation(manifest, res)))

    if lightglue:
        subset = _subset_manifest(manifest, out / "data-lightglue", lightglue_subset)
        hloc = bench_config("hloc", feature)
        glue = replace(hloc.matcher, name="lightglue")
        res = out / "hloc-lightglue" / "results-hloc-lightglue.txt"
        if not records_path(res).is_file() and not cached_only:
            localize_queries(subset, files["hloc"][0], hloc.localizer, res.parent, "hloc", feature_dir=features,
                             global_dir=out, hloc_config=hloc.hloc, matcher_config=glue, label="hloc-lightglue")
        if records_path(res).is_file():
            results.append(BenchResult(LIGHTGLUE, *_evaluation(subset, res), subset=True))

    diag_file = out / f"diagnosis-{config.fusion.tag}.json"  # the fused methods' causes change with it
    diagnosis = json.loads(diag_file.read_text()) if diag_file.is_file() else {}
    todo = [r for r in results if r.method in DIAGNOSED and r.method not in diagnosis]
    if todo and diagnose:
        diagnose_bench(ds, todo, files, diagnosis, diag_file)
    return results, diagnosis


def diagnose_bench(ds: BenchDataset, todo: list[BenchResult], files: dict, diagnosis: dict, path: Path) -> dict:
    """Adds {method: {query: cause}} (bench/query_diagnosis.py) for the direct methods in `todo`
    to `diagnosis`, written to `path` after each method (minutes each on a loaded machine)."""
    import json

    from bench.oracle_retrieval import centre_and_axis, database_poses, pose_close
    from bench.query_diagnosis import diagnose
    from fuseloc.jobs.localize_set import encode_queries, make_localizer
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.queries import read_query_list

    m = load_manifest(ds.manifest).resolve()
    queries = read_query_list(m.queries)
    gt = read_poses(m.ground_truth)
    cameras = {q.name: q.camera for q in queries}
    for r in todo:
        codebook, config = files["fuseloc-heavy" if r.method == ORACLE else r.method]
        book = load_codebook(codebook)
        local, globals_ = encode_queries(QueryEncoder.from_codebook(book), m.images, [q.name for q in queries],
                                         ds.features, ds.out)
        localizer_config = config.localizer
        retrieval_ok = None
        if r.method == ORACLE:
            localizer_config = localizer_config.for_variant("light")
            row = {str(n): j for j, n in enumerate(book.db_image_names)}
            globals_ = {rec.name: book.db_global[row[rec.info["oracle"]]] for rec in r.records}
        elif localizer_config.variant == "heavy":
            db_c, db_a = database_poses(book)
            row = {str(n): j for j, n in enumerate(book.db_image_names)}
            retrieval_ok = {}
            for rec in r.records:
                j = row[rec.info["retrieved"]]
                retrieval_ok[rec.name] = pose_close(*centre_and_axis(gt[rec.name]), db_c[j], db_a[j])
        localizer = make_localizer(book, "fuseloc", localizer_config)
        diagnosis[r.method] = diagnose(r.records, gt, localizer, local, globals_, cameras, retrieval_ok)
        path.write_text(json.dumps(diagnosis, indent=1) + "\n")
        logger.info("%s %s diagnosed", ds.name, r.method)
    return diagnosis


# ----------------------------------------------------------------------------- tables


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def _inliers(e: Evaluation) -> str:
    """Mean PnP inliers per query and their share of all 2D-3D matches: how clean the matches
    are, which still differs between methods where recall saturates."""
    s = e.record_stats
    return f"{s['num_inliers']['mean']:.0f} ({100 * s['num_inliers']['total'] / max(s['num_matches']['total'], 1):.0f}%)"


def format_rows(rows: list[Row]) -> str:
    """Markdown table: method, localized, recall x3, medians, PnP inliers, q/s, memory."""
    th = rows[0].evaluation.thresholds
    head = ["method", "localized", *[threshold_label(t, r) for t, r in th], "median (all)", "median (localized)",
            "PnP inliers", "queries/s", "memory"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        e = row.evaluation
        lines.append("| " + " | ".join([
            row.method, f"{e.num_localized}/{e.num_queries}", *[f"{p:.1f}" for p in e.recall_percent],
            format_pose_error(e.median_translation_error_m, e.median_rotation_error_deg),
            format_pose_error(e.median_translation_error_localized_m, e.median_rotation_error_localized_deg),
            _inliers(e), f"{row.qps:.1f}", _mb(row.memory_bytes)]) + " |")
    return "\n".join(lines)


def format_conditions(rows: list[Row]) -> str:
    conds = list(rows[0].conditions)
    head = ["method", *conds]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        lines.append("| " + " | ".join([row.method, *["/".join(f"{v:.0f}" for v in row.conditions[c]) for c in conds]]) + " |")
    return "\n".join(lines)


def section(name: str, rows: list[Row], seconds: float) -> str:
    text = [f"### {name}", "", format_rows(rows), ""]
    if len(rows[0].conditions) > 1:
        text += [f"Recall per query condition ({' / '.join(threshold_label(t, r) for t, r in rows[0].evaluation.thresholds)}, %):",
                 "", format_conditions(rows), ""]
    logger.info("%s: %.0f s in this invocation (cached stages are reused)", name, seconds)
    return "\n".join(text) + "\n"


def _cell(value: float, interval: tuple[float, float]) -> str:
    """`45.2 [40.1, 50.3]` (percent); `n/a` when undefined."""
    if np.isnan(value):
        return "n/a"
    return f"{100 * value:.1f} [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def query_flags(e: Evaluation, names=None) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(names, within `[N x T]` for e.thresholds, within PRECISION_THRESHOLD `[N]`, localized `[N]`)
    of the queries `names` (all by default)."""
    from fuseloc.pipeline.evaluation import PRECISION_THRESHOLD

    idx = np.arange(e.num_queries) if names is None else np.array([e.names.index(n) for n in names], int)
    t, r = e.translation_errors_m[idx], e.rotation_errors_deg[idx]
    within = np.stack([(t <= tt) & (r <= rr) for tt, rr in e.thresholds], axis=1)
    ok = (t <= PRECISION_THRESHOLD[0]) & (r <= PRECISION_THRESHOLD[1])
    return [e.names[i] for i in idx], within, ok, e.localized[idx]


def interval_cells(groups: list[tuple[Evaluation, str, list[str] | None]]) -> list[str]:
    """Recall at each threshold and precision, with 95 % bootstrap intervals, over the queries of
    one or more evaluations pooled (`groups`: (evaluation, cluster prefix, names or None); the
    prefix keeps two seeds' poses apart). Clusters are query poses (`pose_of`)."""
    from bench.common import bootstrap_interval

    names, within, ok, loc = [], [], [], []
    for e, prefix, subset in groups:
        n, w, o, l = query_flags(e, subset)
        names += [prefix + pose_of(x) for x in n]
        within.append(w), ok.append(o), loc.append(l)
    within, ok, loc = np.concatenate(within), np.concatenate(ok), np.concatenate(loc)
    cells = [_cell(within[:, k].mean(), bootstrap_interval(within[:, k], clusters=names))
             for k in range(within.shape[1])]
    numer, denom = (ok & loc).astype(float), loc.astype(float)
    precision = numer.sum() / denom.sum() if denom.sum() else float("nan")
    cells.append(_cell(precision, bootstrap_interval(numer, denom, clusters=names)))
    return cells


def bench_table(results_by_seed: dict[str, list[BenchResult]], condition: str | None = None,
                subset_only: bool = False, poses: dict[str, set] | None = None) -> str:
    """Rows: methods; cells pooled over the seeds in `results_by_seed` (one seed: that seed),
    for the queries of `condition` (None: all), on the LightGlue subset when `subset_only`, of
    the query poses `poses[seed]` when given."""
    from bench.common import markdown_table

    first = next(iter(results_by_seed.values()))
    th = first[0].evaluation.thresholds
    head = ["method", "queries", *[threshold_label(t, r) for t, r in th], "precision (5m/10°)"]
    rows = []
    for r0 in first:
        if not all(any(r.method == r0.method for r in results) for results in results_by_seed.values()):
            continue  # not run on every seed: in the per-seed tables only
        groups = []
        for seed, results in results_by_seed.items():
            e = next(r for r in results if r.method == r0.method).evaluation
            names = [n for n in e.names if (condition is None or condition_of(n) == condition)
                     and (not subset_only or lightglue_subset(n)) and (poses is None or pose_of(n) in poses[seed])]
            groups.append((e, seed + "/", names))
        n = sum(len(g[2]) for g in groups)
        label = r0.method + (f" (first {LIGHTGLUE_POSES} poses)" if r0.subset and not subset_only else "")
        rows.append([label, str(n), *interval_cells(groups)])
    return markdown_table(head, rows)


def difference_table(results_by_seed: dict[str, list[BenchResult]], pairs) -> str:
    """Paired differences in recall (points) at each threshold, pooled over the seeds, with 95 %
    bootstrap intervals over query poses: (a, b) -> recall(a) - recall(b)."""
    from bench.common import bootstrap_interval, markdown_table

    first = next(iter(results_by_seed.values()))
    th = first[0].evaluation.thresholds
    rows = []
    for a, b in pairs:
        if not all({a, b} <= {r.method for r in results} for results in results_by_seed.values()):
            continue
        diffs, clusters = [], []
        for seed, results in results_by_seed.items():
            by = {r.method: r.evaluation for r in results}
            _, wa, _, _ = query_flags(by[a])
            _, wb, _, _ = query_flags(by[b], list(by[a].names))
            diffs.append(wa.astype(float) - wb.astype(float))
            clusters += [seed + "/" + pose_of(n) for n in by[a].names]
        d = np.concatenate(diffs)
        cells = []
        for k in range(d.shape[1]):
            lo, hi = bootstrap_interval(d[:, k], clusters=clusters)
            cells.append(f"{100 * d[:, k].mean():+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]")
        rows.append([f"{a} - {b}", *cells])
    return markdown_table(["difference", *[threshold_label(t, r) for t, r in th]], rows)


def diagnosis_table(diagnoses: dict[str, dict]) -> str:
    """Lost queries at (0.25 m, 2 deg) by cause, per method, pooled over seeds, per condition."""
    from bench.common import markdown_table
    from bench.query_diagnosis import CAUSES, tally

    rows = []
    methods = [m for m in DIAGNOSED if all(m in d for d in diagnoses.values())]
    for method in methods:
        causes = {f"{seed}/{q}": c for seed, d in diagnoses.items() for q, c in d[method].items()}
        t = tally(causes, lambda n: condition_of(n.split("/", 1)[1]))
        for cond in ["all", *CITY_CONDITIONS]:
            c = t.get(cond)
            if not c:
                continue
            total = sum(c.values())
            rows.append([method, cond, str(total), str(c["ok"]),
                         *[f"{c[k]} ({100 * c[k] / total:.0f}%)" for k in CAUSES]])
    return markdown_table(["method", "condition", "queries", "within 0.25m/2°", *CAUSES], rows)


def localizability_table(names: list[str], out_root: Path, feature: dict | None) -> str:
    """Share of query poses with at least MIN_POINTS depth-consistent points of the benchmark's
    map, on the benchmark scenes and on `small` (whose database images are the same as
    `small-bench`'s for a seed, so the same map serves both; checked by hash)."""
    from bench.common import markdown_table
    from fuseloc.pipeline.localizability import MIN_POINTS, localizable_share, scene_query_localizability
    from fuseloc.storage.colmap import read_model

    rows = []
    for name in names:
        seed = BENCH_SCENES[name]
        model = read_model(bench_map(name, out_root, feature))
        bench_dir, old = bench_scene(name), small_scene(name)
        scenes = [("small-bench", bench_dir)]
        if (old / "dataset.json").is_file():
            same = _db_digest(old) == _db_digest(bench_dir)
            scenes.insert(0, ("small" + ("" if same else " (other database images!)"), old))
        for preset, folder in scenes:
            counts = scene_query_localizability(folder, model)
            v = np.array(list(counts.values()))
            rows.append([preset, str(seed), str(len(v)), f"{100 * localizable_share(counts):.1f} %",
                         f"{int(np.sum(v <= 1))}", f"{int(np.sum(v < 20))}", f"{np.median(v):.0f}"])
    head = ["preset", "seed", "query poses", f"localizable (>= {MIN_POINTS} map points)", "<= 1 point",
            "< 20 points", "median map points in view"]
    return markdown_table(head, rows)


def feature_comparison(names: list[str], out_root: Path, features: list[str],
                       figure: Path | None = None) -> str:
    """The local features side by side on the benchmark scenes (issue 17, item 5), from the
    stages each `--bench-feature F` run left on disk (a feature or method not run on every seed
    is left out). Rows: feature and method; cells pooled over the seeds, recall per condition
    at (0.25 m, 2 deg), night also at (5 m, 10 deg), and precision, with 95 % intervals where
    the bars are read. `figure`: the same recall as grouped bars, one panel per method."""
    from bench.common import markdown_table

    head = ["feature", "method", "queries", "all 0.25m/2°", *[f"{c} 0.25m/2°" for c in CITY_CONDITIONS[:-1]],
            "night 0.25m/2°", "night 5m/10°", "precision (5m/10°)"]
    rows, bars = [], {}  # bars: {method: {feature tag: [(recall, (lo, hi)) per condition]}}
    for name in features:
        feature = bench_feature(name)
        lightglue = has_lightglue(feature)
        by_seed = {n: run_bench_scene(n, out_root, feature, lightglue, diagnose=False, cached_only=True)[0]
                   for n in names}
        tag = bench_config("vanilla", feature).feature.tag
        methods = [r.method for r in next(iter(by_seed.values()))
                   if all(any(x.method == r.method for x in rs) for rs in by_seed.values())]
        for method in methods:
            def pooled(condition=None):
                groups = []
                for seed, results in by_seed.items():
                    e = next(r for r in results if r.method == method).evaluation
                    groups.append((e, seed + "/", [n for n in e.names if condition in (None, condition_of(n))]))
                return sum(len(g[2]) for g in groups), groups

            n, every = pooled()
            per = [interval_cells(pooled(c)[1]) for c in CITY_CONDITIONS]
            subset = any(r.subset for r in next(iter(by_seed.values())) if r.method == method)
            label = method + (f" (first {LIGHTGLUE_POSES} poses)" if subset else "")
            cells = interval_cells(every)
            rows.append([tag, label, str(n), cells[0], *[p[0].split(" [")[0] for p in per[:-1]], per[-1][0],
                         per[-1][-2], cells[-1]])
            bars.setdefault(label, {})[tag] = [_parse_cell(p[0]) for p in per]
    if figure is not None:
        plot_features(bars, figure, " + ".join(names))
    return markdown_table(head, rows)


def _parse_cell(cell: str) -> tuple[float, tuple[float, float]]:
    """`45.2 [40.1, 50.3]` -> (45.2, (40.1, 50.3)); `n/a` -> NaN."""
    if cell == "n/a":
        return math.nan, (math.nan, math.nan)
    value, interval = cell.split(" [")
    lo, hi = interval.rstrip("]").split(", ")
    return float(value), (float(lo), float(hi))


def plot_features(bars: dict[str, dict[str, list]], path: Path, scenes: str) -> Path:
    """Recall at (0.25 m, 2 deg) per query condition, one bar per local feature with its 95 %
    interval, one panel per method."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    from fuseloc.pipeline.viz import _save

    tags = list(dict.fromkeys(t for by_feature in bars.values() for t in by_feature))  # one colour each
    cols = min(len(bars), 3)
    rows = -(-len(bars) // cols)
    fig = Figure(figsize=(5.0 * cols, 3.4 * rows + 0.6), dpi=110, layout="constrained")
    for i, (method, by_feature) in enumerate(bars.items()):
        ax = fig.add_subplot(rows, cols, i + 1)
        width = 0.8 / len(tags)
        for tag, values in by_feature.items():
            k = tags.index(tag)
            x = np.arange(len(CITY_CONDITIONS)) + (k - (len(tags) - 1) / 2) * width
            y = np.array([v for v, _ in values])
            err = np.array([[v - lo, hi - v] for v, (lo, hi) in values]).T
            ax.bar(x, y, width, yerr=err, capsize=2, label=tag, color=f"C{k}")
        ax.set_xticks(np.arange(len(CITY_CONDITIONS)), CITY_CONDITIONS)
        ax.set_title(method, fontsize=10)
        ax.set_ylabel("recall at 0.25m/2° (%)")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    handles = [Patch(color=f"C{k}", label=t)
               for k, t in enumerate(tags)]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(tags), fontsize=8)
    fig.suptitle(f"{scenes}: recall per query condition and local feature (95 % intervals)", fontsize=10)
    return _save(fig, path)


def bench_sections(names: list[str], out_root: Path, feature: dict | None, lightglue: bool,
                   diagnose: bool = True, cached_only: bool = False) -> str:
    from fuseloc.pipeline.localizability import MIN_POINTS, scene_query_localizability
    from fuseloc.storage.colmap import read_model

    by_seed, diagnoses, localizable = {}, {}, {}
    for name in names:
        results, diagnosis = run_bench_scene(name, out_root, feature, lightglue, diagnose=diagnose,
                                             cached_only=cached_only)
        by_seed[name], diagnoses[name] = results, diagnosis
        counts = scene_query_localizability(bench_scene(name), read_model(bench_map(name, out_root, feature)))
        localizable[name] = {p for p, c in counts.items() if c >= MIN_POINTS}
    tag = bench_config("vanilla", feature).feature.tag
    text = [f"## Localizable queries ({tag} map)", "", localizability_table(names, out_root, feature), ""]
    pooled = " + ".join(names) + f", {tag}"
    text += [f"## {pooled}: all conditions" + (" (the seeds pooled)" if len(names) > 1 else ""), "",
             bench_table(by_seed), ""]
    text += ["Paired differences (points), pooled over the seeds:", "",
             difference_table(by_seed, [("fuseloc-heavy", "local-only"), ("fuseloc-light", "local-only"),
                                        ("fuseloc-heavy", "hloc"), (ORACLE, "fuseloc-heavy")]), ""]
    for cond in CITY_CONDITIONS:
        if any(condition_of(n) == cond for r in by_seed.values() for n in r[0].evaluation.names):
            text += [f"### {pooled}: {cond}", "", bench_table(by_seed, cond), ""]
    if lightglue:
        text += [f"### {pooled}: the LightGlue subset (first {LIGHTGLUE_POSES} query poses, every condition)", "",
                 bench_table(by_seed, subset_only=True), ""]
    if len(names) > 1:
        for name in names:
            text += [f"### {name} alone: all conditions", "", bench_table({name: by_seed[name]}), ""]
    diagnosed = {n: d for n, d in diagnoses.items() if d}
    if diagnosed:
        text += [f"## Where the queries are lost (at 0.25m/2°; bench/query_diagnosis.py; {' + '.join(diagnosed)})", "",
                 diagnosis_table(diagnosed), ""]
    share = {n: len(localizable[n]) / max(1, len({pose_of(x) for x in by_seed[n][0].evaluation.names})) for n in names}
    text += [f"Localizable share of the benchmark's query poses (>= {MIN_POINTS} map points): "
             + ", ".join(f"{n} {100 * v:.1f} %" for n, v in share.items()), ""]
    if min(share.values()) < 1.0:
        text += [f"### {pooled}: the localizable query poses only (>= {MIN_POINTS} map points), all conditions", "",
                 bench_table(by_seed, poses=localizable), ""]
    return "\n".join(text) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["strecha", "strecha-hard"], choices=DATASETS)
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--docs", type=Path, default=None, help="write the tables into this markdown file")
    ap.add_argument("--bench-feature", choices=("default", *FEATURES), default="default",
                    help="local features on the benchmark scenes: the project's default, or a feature by name at "
                         "1024 keypoints and 1024 px (sift reuses the database features and map of the SIFT "
                         "sweep on `small`); the LightGlue reference runs for the features LightGlue has "
                         "weights for")
    ap.add_argument("--compare-features", nargs="+", default=None, metavar="FEATURE",
                    help="benchmark scenes: the features' tables side by side, from the stages their "
                         "--bench-feature runs left on disk (runs nothing)")
    ap.add_argument("--figure", type=Path, default=None, help="with --compare-features: the recall per "
                    "condition as grouped bars (PNG)")
    ap.add_argument("--only", default=None, help="benchmark scenes: run this one method's stage and stop "
                    "(methods side by side in separate processes; a last run without it makes the tables)")
    ap.add_argument("--part", default=None, help="with --only: K/N, the query poses whose index is K mod N "
                    "(a method in N processes; the last run merges the parts)")
    ap.add_argument("--no-lightglue", action="store_true", help="benchmark scenes: leave out the LightGlue "
                    "reference (tens of CPU-seconds a query) where none is cached yet")
    ap.add_argument("--cached-only", action="store_true", help="benchmark scenes: tables from the stages "
                    "on disk only (a method not run yet on a seed is left out of the pooled tables)")
    ap.add_argument("--no-diagnose", action="store_true", help="benchmark scenes: no per-query diagnosis "
                    "(bench/query_diagnosis.py) where none is cached yet")
    ap.add_argument("--threads", type=int, default=None, help="FAISS, torch and BLAS threads (default: all)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    if args.threads:
        from bench.common import set_threads

        set_threads(args.threads)
    from bench.common import load_average

    start_load = load_average()
    logger.info("start: %s", start_load)
    sections = []
    bench = [n for n in args.datasets if n in BENCH_SCENES]
    if bench:
        t = time.perf_counter()
        if args.compare_features:
            table = feature_comparison(bench, args.out, args.compare_features, args.figure)
            print(table)
            if args.docs is not None:
                args.docs.write_text(table + "\n")
            return 0
        feature = bench_feature(args.bench_feature)
        lightglue = has_lightglue(feature) and not args.no_lightglue
        if args.only is not None:
            for name in bench:
                part = tuple(int(x) for x in args.part.split("/")) if args.part else None
                run_bench_scene(name, args.out, feature, lightglue, only=args.only, part=part)
            return 0
        sections.append(bench_sections(bench, args.out, feature, lightglue=lightglue,
                                       diagnose=not args.no_diagnose, cached_only=args.cached_only))
        logger.info("benchmark scenes: %.0f s in this invocation; %s", time.perf_counter() - t, load_average())
        print(sections[-1], flush=True)
    for name in [n for n in args.datasets if n not in BENCH_SCENES]:
        t = time.perf_counter()
        rows = run_dataset(name, args.out)
        sections.append(section(name, rows, time.perf_counter() - t))
        print(sections[-1], flush=True)
    if args.docs is not None:
        command = "-m bench.fuseloc_benchmark --datasets " + " ".join(args.datasets) + f" --out {args.out}"
        if bench:
            command += f" --bench-feature {args.bench_feature}" + (f" --threads {args.threads}" if args.threads else "")
        head = (BENCH_HEAD if bench else DOC_HEAD).format(command=command, start=start_load, end=load_average())
        write_with_notes(args.docs, head + "\n".join(sections))
        print(f"wrote {args.docs}")
    return 0


BENCH_HEAD = """# Benchmark: FUSELOC vs local-only vs hierarchical localization

Produced by `.venv/bin/python {command}` (see the script's docstring and "benchmark scenes" in
it for what is measured) on the shared 2-core CPU machine, no GPU ({start} at the start, {end} at
the end; every stage is cached, so these are the loads of the last, resuming invocation).

Scenes: `fuseloc scene make --preset small-bench --seed S` (outputs/bench-scenes/small-bench-sS):
`small`'s city and database drive (304 database images, the same bytes as `small`'s), 110 query
poses placed where the database drove and kept only when their true view holds at least 4500
database-seen surface points (pipeline/scene/coverage.py), each under day, underexposed, blur
and night: 440 query images per seed. Methods: the pipeline presets as a user gets them
(`vanilla` = local-only, `fuseloc-light`, `fuseloc-heavy`, `hloc`: fusion, localizer,
covisibility, verification and RANSAC of the presets), with the local features named in the
section titles; `heavy, oracle retrieval` = fuseloc-heavy fused with the global descriptor of the
query's true nearest database view (bench/oracle_retrieval.py's oracle); `hloc, LightGlue` =
the hloc preset with LightGlue (for the section's local feature) instead of mutual NN, on the
first 25 query poses.

Every cell: the value and its 95 % bootstrap interval (2000 resamples, seeded;
`bench.common.bootstrap_interval`). The bootstrap resamples query poses, not query images: the
four conditions of a pose share its place and view, so their outcomes go together, and treating
them as four independent draws would make the intervals too narrow. Recall: share of all
queries within the threshold; precision: share of the returned poses within (5 m, 10°). Seeds
pooled: the queries of both seeds, poses of either seed resampled.

"""

NOTES_MARKER = "<!-- findings: hand-written, kept when the tables are regenerated -->"
DOC_HEAD = """# Benchmark: FUSELOC vs local-only vs hierarchical localization

Produced by `.venv/bin/python {command}` (see the script's docstring for what is measured),
on the shared 2-core CPU machine (no GPU was lent to this task).

Setup, the same for every method: SIFT (pycolmap, RootSIFT), 1024 keypoints, longest side 1024 px;
map triangulated from the known database poses (`fuseloc map triangulate` logic, mutual-NN + ratio
0.8, matches verified against the known epipolar geometry, two-view tracks kept); global
descriptor VLAD-64 over the same SIFT descriptors (8192-D, vocabulary fitted on the database);
truncation `random-0` (8192 -> 128); exact (flat) FAISS search, k = 1, no ratio test (the
paper's matching); PoseLib RANSAC-PnP, 8 px, at most 10k iterations, refinement on. Method
names: `paper lX` is the paper's formula with lambda = X; `unit` rescales the truncated global to
unit norm before mixing; `norm` L2-normalises the fused descriptors (`normalize="after"`);
`+covis` votes the matches down to those whose point one of the 10 most-voted database images
observes before RANSAC (`pipeline.covisibility`; its memory adds the point-to-image incidence).
Columns: recall (%) at the benchmark thresholds; median errors over all queries (failures are
infinite) and over localized ones; queries/s of matching + pose only (feature extraction
excluded; exact search on both cores, which dominates on the city maps: the timed comparison at
approximate-search settings, one thread, methods interleaved, is `bench/query_speed.py`'s);
memory that localization holds: codebook = fp16 descriptors + fp64 xyz (heavy: + fp32 database
global descriptors); hloc = database keypoints (fp32) + local descriptors (fp16, as hloc stores
them) + fp32 global descriptors.

"""

if __name__ == "__main__":
    sys.exit(main())
