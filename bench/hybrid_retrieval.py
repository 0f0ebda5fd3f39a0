"""VLAD beside the map-trained place head, and their concatenation: retrieval, and heavy with it.

Heavy fuses the query with the global descriptor of the database image retrieval returns, so
a better retrieval shows up in heavy's recall. This bench asks how much of the gap between
heavy and heavy with oracle retrieval a descriptor trained on the map closes, on the benchmark
scenes, in three steps per scene (the first two are bench/place_descriptor.py's):

    .venv/bin/python -m bench.place_descriptor cache --dataset outputs/bench-scenes/small-bench-s0 \\
        --out outputs/place/small-bench-views.pt
    .venv/bin/python -m bench.place_descriptor head --cache outputs/place/small-bench-views.pt \\
        --pca 256 --save outputs/place/small-bench.npz
    (the same for small-bench-s1: outputs/bench-scenes/small-bench-s1, outputs/place/small-bench-s1*)
    .venv/bin/python -m bench.hybrid_retrieval --datasets small-bench small-bench-s1 --weights 0.4 0.5

Descriptors: `vlad` (the benchmark's VLAD-64 over RootSIFT, as shipped), `place` (the head
trained on the database images and poses only, PCA-whitened to 256; `--place-key trained` for
the head before whitening), and `concat wW`: [sqrt(1 - W) * vlad, sqrt(W) * place], each part
L2-normalised first, so W is the place part's share of the cosine similarity. Reported per
scene: recall@1 by pose (top-1 camera within 10 m and 45 deg, bench/oracle_retrieval.py's
rule) per condition; then heavy (the `fuseloc-heavy` preset's localizer as shipped, with the
benchmark's codebook) fused with the global of each retrieval's top-1 database image, as the
benchmark's oracle run does with the true nearest view: recall at (0.25 m, 2 deg) per
condition and precision; pooled over the scenes, each concatenation's paired difference to
VLAD with a 95 % bootstrap interval over query poses. The `vlad` row reproduces the
benchmark's fuseloc-heavy row (the same retrieval, localizer and codebook).

Training sees no query; but W is a free parameter, and a W picked on these queries is tuned on
the test: quote a W fixed beforehand (0.5, equal shares) or chosen on other queries. City-small
(`--datasets city-small city-small-s1`, its place caches from `--dataset outputs/city-small`)
has other query poses in the same kind of city: the place to choose W.

Measured 2026-12-18, quiet machine (load 1-2), one thread (docs/place-descriptor.md has the
tables). Benchmark scenes, pooled (880 queries), heavy at (0.25 m, 2 deg): VLAD 52.5, concat
W 0.2 / 0.3 / 0.4 / 0.5: +1.8 / +1.9 / +2.8 / +2.4 points (W 0.3 +1.9 [+0.5, +3.6]), oracle
+6.0. City-small, pooled (192 queries): VLAD 37.0, W 0.2-0.6: -0.5 to -2.1 (intervals include
0), oracle +4.7. W 0.3, the best recall@1 of city-small's best two, is the held-out choice.
Those were the 32-cluster head's (`place-xfeat-k32`). With the 128-cluster preset (`--place
outputs/place/<scene>-k128.npz`, saved by `head --save`), benchmark scenes pooled: the head
alone +1.7 [-0.9, +4.2], W 0.3 / 0.5 / 0.7 +1.6 / +1.7 / +1.9; with 64 clusters +2.3 alone,
+2.3 / +3.1 / +3.4 concatenated. City-small: within -1.0 and 0.0 of VLAD for every W.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, bootstrap_interval, load_average, markdown_table, set_threads
from bench.fuseloc_benchmark import (
    BENCH_SCENES,
    CITY_SEEDS,
    bench_config,
    bench_feature,
    condition_of,
    pose_of,
    prepare_bench_scene,
    prepare_dataset,
    query_flags,
)
from bench.truncation_retrieval import load_scene_retrieval
from fuseloc.pipeline.features import FEATURES


def place_descriptors(path: Path, key: str, db_names: list[str], query_names: list[str]):
    """(`[M x d]`, `[Q x d]`) L2-normalised rows of `path` (bench/place_descriptor.py head --save)
    for the database and query images, by name."""
    from fuseloc.pipeline.global_features.base import l2_normalise

    saved = np.load(path)
    row = {str(n): i for i, n in enumerate(saved["names"])}
    missing = [n for n in [*db_names, *query_names] if n not in row]
    if missing:
        raise SystemExit(f"{path}: no descriptor of {len(missing)} images (e.g. {missing[0]}): another scene?")
    d = saved[key]
    return l2_normalise(d[[row[n] for n in db_names]]), l2_normalise(d[[row[n] for n in query_names]])


def retrievals(vlad_db, vlad_q, place_db, place_q, weights) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """label -> (database `[M x G]`, queries `[Q x G]`) of every compared descriptor."""
    from fuseloc.pipeline.global_features.base import l2_normalise

    vlad_db, vlad_q = l2_normalise(vlad_db), l2_normalise(vlad_q)
    out = {"vlad": (vlad_db, vlad_q), "place": (place_db, place_q)}
    for w in weights:
        a, b = np.sqrt(1 - w), np.sqrt(w)
        out[f"concat w{w:g}"] = (np.hstack([a * vlad_db, b * place_db]), np.hstack([a * vlad_q, b * place_q]))
    return out


def run_scene(name: str, place: Path, key: str, weights, feature: dict | None = None):
    """(recall@1 rows, heavy rows, {label: heavy within (0.25 m, 2 deg) `[Q]`}, the queries'
    bootstrap clusters `[Q]`) of one scene."""
    from bench.oracle_retrieval import centre_and_axis, oracle_images
    from fuseloc.jobs.localize_set import codebook_path, encode_queries, global_tag, make_localizer
    from fuseloc.pipeline.evaluation import estimates_from_records, evaluate
    from fuseloc.pipeline.global_features.retrieval import nearest_database_images
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.queries import read_query_list

    out_root = ROOT / "outputs" / "bench"
    if feature is not None and name not in BENCH_SCENES:
        raise SystemExit(f"{name}: --bench-feature needs a benchmark scene ({', '.join(BENCH_SCENES)})")
    ds = prepare_bench_scene(name, out_root, feature) if name in BENCH_SCENES else prepare_dataset(name, out_root)
    config = bench_config("fuseloc-heavy", feature)
    book = load_codebook(codebook_path(ds.out, config.feature, global_tag(config.global_descriptor), config.fusion))
    scene = load_scene_retrieval(name, out_root, feature)  # checks that its globals list the codebook's images
    m = load_manifest(ds.manifest).resolve()
    queries = {q.name: q for q in read_query_list(m.queries)}
    names = scene.names
    gt = {n: scene.ground_truth[n] for n in names}  # the queries with cached globals (city-small: 4 conditions)
    db_names = [str(n) for n in book.db_image_names]
    place_db, place_q = place_descriptors(place, key, db_names, names)
    compared = retrievals(scene.db, scene.queries, place_db, place_q, weights)
    conditions = sorted({condition_of(n) for n in names})
    cond = np.array([condition_of(n) for n in names])

    recall_rows = []
    for label, (x, q) in compared.items():
        ok = scene.top1_correct(x, q)
        recall_rows.append([name, label, *[f"{ok[cond == c].mean():.3f}" for c in conditions], f"{ok.mean():.3f}"])
    top1 = {label: nearest_database_images(q, x)[0][:, 0] for label, (x, q) in compared.items()}
    qc, qa = (np.array(v) for v in zip(*(centre_and_axis(gt[n]) for n in names)))
    top1["oracle"] = oracle_images(qc, qa, scene.db_centres, scene.db_axes)[0]

    qlocal, _ = encode_queries(QueryEncoder.from_codebook(book), m.images, names, ds.features, ds.out)
    localizer = make_localizer(book, "fuseloc", config.localizer.for_variant("light"))
    flags, heavy_rows = {}, []
    for label, top in top1.items():
        t = time.perf_counter()
        results = [localizer.localize_features(qlocal[n], book.db_global[top[i]], queries[n].camera, n)
                   for i, n in enumerate(names)]
        _, within, right, localized = query_flags(evaluate(estimates_from_records(results), gt), names)
        fine = flags[label] = within[:, 0]
        precision = 100 * right[localized].mean() if localized.any() else float("nan")
        coarse = [f"{100 * (right & localized)[cond == 'night'].mean():.1f}"] if "night" in conditions else []
        heavy_rows.append([name, label, f"{100 * fine.mean():.1f}", f"{precision:.1f}",
                           *[f"{100 * fine[cond == c].mean():.1f}" for c in conditions], *coarse])
        print(f"{name} heavy, {label} retrieval: {heavy_rows[-1][2]} % ({time.perf_counter() - t:.0f} s, "
              f"{load_average()})", flush=True)
    poses = np.array([f"{name}/{pose_of(n)}" for n in names])
    return [["scene", "descriptor", *conditions, "all"]] + recall_rows, \
        [["scene", "retrieval", "(0.25 m, 2°)", "precision (5 m, 10°)", *conditions,
          *(["night (5 m, 10°)"] if "night" in conditions else [])]] + heavy_rows, flags, poses


def pooled_differences(per_scene: list[dict], poses: np.ndarray) -> list[list[str]]:
    """Each retrieval's heavy recall and its paired difference to VLAD's, pooled over the scenes
    (`poses`: the bootstrap cluster of every pooled query)."""
    rows = []
    for label in per_scene[0]:
        fine = np.concatenate([f[label] for f in per_scene]).astype(float)
        base = np.concatenate([f["vlad"] for f in per_scene]).astype(float)
        lo, hi = bootstrap_interval(fine, clusters=poses)
        dlo, dhi = bootstrap_interval(fine - base, clusters=poses)
        rows.append([label, f"{100 * fine.mean():.1f} [{100 * lo:.1f}, {100 * hi:.1f}]",
                     f"{100 * (fine - base).mean():+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"])
    return [["retrieval", "heavy (0.25 m, 2°), pooled", "minus heavy with VLAD"]] + rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=list(BENCH_SCENES), choices=[*BENCH_SCENES, *CITY_SEEDS])
    ap.add_argument("--place", nargs="+", type=Path, default=None,
                    help="the head's saved descriptors per dataset (default outputs/place/<dataset>.npz)")
    ap.add_argument("--place-key", default="descriptors", choices=["descriptors", "trained"],
                    help="descriptors: PCA-whitened (the place-xfeat default); trained: before whitening")
    ap.add_argument("--weights", type=float, nargs="+", default=[0.4, 0.5], help="the place part's share W")
    ap.add_argument("--bench-feature", choices=("default", *FEATURES), default="default",
                    help="the benchmark scenes' local feature (its map, codebook and VLAD; bench.fuseloc_benchmark "
                         "--bench-feature F must have run)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    places = args.place or [ROOT / "outputs" / "place" / f"{d}.npz" for d in args.datasets]
    if len(places) != len(args.datasets):
        ap.error("--place takes one file per dataset")
    if any(not 0 < w < 1 for w in args.weights):
        ap.error("--weights must be in (0, 1)")
    set_threads(args.threads)
    print(f"{args.threads} thread(s); before: {load_average()}", flush=True)
    recall, heavy, flags, poses = [], [], [], []
    for dataset, place in zip(args.datasets, places):
        r, h, f, c = run_scene(dataset, place, args.place_key, args.weights, bench_feature(args.bench_feature))
        recall += r if not recall else r[1:]
        heavy += h if not heavy else h[1:]
        flags.append(f)
        poses.append(c)
    print(f"after: {load_average()}\n\nrecall@1 by pose:\n\n" + markdown_table(recall[0], recall[1:]))
    print("\nheavy with each retrieval's top-1:\n\n" + markdown_table(heavy[0], heavy[1:]))
    pooled = pooled_differences(flags, np.concatenate(poses))
    print(f"\npooled over {', '.join(args.datasets)}:\n\n" + markdown_table(pooled[0], pooled[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
