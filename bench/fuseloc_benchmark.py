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
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.index import IndexConfig
from fuseloc.pipeline.localize import LocalizerConfig
from fuseloc.pipeline.pose import PoseConfig

logger = logging.getLogger("fuseloc_benchmark")

STRECHA_SCENES = ("fountain-P11", "entry-P10", "Herz-Jesus-P25")
DATASETS = ("strecha", "strecha-hard", "city-small", "city-small-s1")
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


def dataset_manifest(name: str, out: Path) -> Path:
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["strecha", "strecha-hard"], choices=DATASETS)
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--docs", type=Path, default=None, help="write the tables into this markdown file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    sections = []
    for name in args.datasets:
        t = time.perf_counter()
        rows = run_dataset(name, args.out)
        sections.append(section(name, rows, time.perf_counter() - t))
        print(sections[-1], flush=True)
    if args.docs is not None:
        command = "bench/fuseloc_benchmark.py --datasets " + " ".join(args.datasets) + f" --out {args.out}"
        write_with_notes(args.docs, DOC_HEAD.format(command=command) + "\n".join(sections))
        print(f"wrote {args.docs}")
    return 0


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
