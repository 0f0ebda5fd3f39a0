"""Harder real queries on the merged Strecha map: small keypoint budgets and night-like photos.

    .venv/bin/python -m bench.strecha_hard_queries

Issue 4, item 6(c). The map is `bench/fuseloc_benchmark.py`'s `strecha` dataset as cached in
outputs/bench/strecha (the three scenes in one world frame, database side unchanged: SIFT 1024
keypoints @ 1024 px, triangulated map of 5,568 points, VLAD-64 globals, the codebooks). Placement:
Herz-Jesus-P25 is moved +1000 m on x; fountain-P11 and entry-P10 keep the common world frame
their ground truth shares (the data's README), where their camera centres lie ~24 m apart
(centroids (-14.0, -4.7, 0.1) m and (9.5, -6.9, 0.4) m): not far apart, but a pose at the other
site is still ~20 m off, and their cross-scene matches are correct geometry, not aliasing; so
the cached map is reused as it is.

Queries: the dataset's 15 (i % 3 == 1: 4 fountain-P11, 3 entry-P10, 8 Herz-Jesus-P25) under three
conditions x three budgets. `day`: the photo unchanged. `dark`: a harsher stress test, `NIGHT["dark"]`. `night`: `night_like(image, name)`, a
deterministic photometric transform applied at the extraction resolution (the photo is first
shrunk to 1024 px exactly as the extractor would, so the noise is what the detector sees):
linearise (sRGB ~ gamma 2.2), exposure x0.25, warm sodium-light tint (RGB gains 1.2, 1.0, 0.7),
Gaussian blur sigma 0.7 px, re-encode with gamma 1.8 (darker mid-tones), Gaussian read noise
sigma 4/255 seeded per image name, 8-bit quantisation (the city renderer's
`pipeline.scene.render.apply_condition` does the photographing). Budgets 256, 512, 1024:
SIFT `FeatureConfig(name="sift", max_keypoints=budget, resize_max=1024)` (COLMAP keeps the
coarsest-scale features); the query's VLAD is computed from those same keypoints with the map's
fitted vocabulary (`QueryEncoder.from_codebook(codebook)`).
Query features are cached in outputs/bench/strecha/hard-queries/<condition>-<tag>/ (FeatureStore).

Methods: local-only (vanilla codebook, lambda = 1), light and heavy for the paper l0.5 and the
unit l0.7 codebooks, each also with the covisibility vote (top 10 images), and hloc (top-10
retrieval by the same VLAD, mutual-NN + ratio 0.8 2D-2D matching, lifted through the map). One
pose setup (fuseloc_benchmark.POSE: PoseLib RANSAC-PnP, 8 px, <= 10k iterations), exact search.
Scored with `pipeline.evaluation.pose_error` against the dataset's ground truth. Cells: recall
(%) at (0.25 m, 2 deg) and the median camera-centre error of the localized queries; the
per-scene table gives the counts within (0.25 m, 2 deg) per scene (fountain/entry/Herz-Jesus of
4/3/8); the last table counts localized poses more than 1 m off (wrong place).

Measured 2026-12-14 15:13-15:18 UTC on the shared 2-core CPU machine, load average 1.6-2.8, cold
caches: 316 s in all (135 SIFT extractions 16-29 s per 15, localization of 11 methods 6-22 s per
column); with the query features cached a rerun takes ~90-120 s. Two runs gave identical tables,
and a third after RANSAC became bounded by min_inliers (`PoseConfig.bound_by_min_inliers`;
18:05 UTC, 88 s) gave them again, cell for cell.
Besides the brief's `night`, a harsher `dark` column (NIGHT["dark"]) is included as a stress test.

Queries (mean SIFT keypoints kept; queries whose VLAD top-1 database image is in their own scene):

| method | day 256 | day 512 | day 1024 | night 256 | night 512 | night 1024 | dark 256 | dark 512 | dark 1024 |
|---|---|---|---|---|---|---|---|---|---|
| SIFT keypoints (mean) | 256 | 512 | 1024 | 256 | 512 | 1024 | 206 | 275 | 277 |
| VLAD top-1 in the query's scene | 15/15 | 15/15 | 15/15 | 15/15 | 15/15 | 15/15 | 12/15 | 12/15 | 12/15 |

Recall (%) at (0.25 m, 2 deg) · median camera-centre error of the localized queries (15 per column):

| method | day 256 | day 512 | day 1024 | night 256 | night 512 | night 1024 | dark 256 | dark 512 | dark 1024 |
|---|---|---|---|---|---|---|---|---|---|
| local-only | 100 · 1.7 cm | 100 · 1.0 cm | 100 · 0.7 cm | 100 · 1.0 cm | 100 · 0.9 cm | 100 · 0.7 cm | 87 · 2.8 cm | 80 · 2.7 cm | 80 · 2.7 cm |
| local-only +covis | 100 · 1.7 cm | 100 · 1.0 cm | 100 · 0.7 cm | 100 · 1.0 cm | 100 · 0.9 cm | 100 · 0.7 cm | 80 · 2.6 cm | 80 · 2.6 cm | 80 · 2.6 cm |
| light paper l0.5 | 100 · 1.9 cm | 100 · 1.0 cm | 100 · 0.6 cm | 100 · 1.1 cm | 100 · 1.0 cm | 100 · 0.8 cm | 87 · 3.1 cm | 80 · 2.8 cm | 80 · 2.8 cm |
| heavy paper l0.5 | 100 · 1.7 cm | 100 · 0.8 cm | 100 · 0.6 cm | 100 · 1.2 cm | 100 · 1.0 cm | 100 · 0.7 cm | 87 · 3.0 cm | 80 · 2.9 cm | 80 · 2.9 cm |
| light paper l0.5 +covis | 100 · 1.9 cm | 100 · 1.0 cm | 100 · 0.6 cm | 100 · 1.3 cm | 100 · 1.0 cm | 100 · 0.8 cm | 80 · 2.2 cm | 80 · 2.2 cm | 80 · 2.2 cm |
| heavy paper l0.5 +covis | 100 · 1.9 cm | 100 · 0.9 cm | 100 · 0.6 cm | 100 · 1.2 cm | 100 · 1.0 cm | 100 · 0.7 cm | 80 · 3.0 cm | 80 · 3.0 cm | 80 · 3.0 cm |
| light unit l0.7 | 100 · 1.9 cm | 100 · 0.9 cm | 100 · 0.6 cm | 100 · 1.7 cm | 100 · 0.9 cm | 100 · 0.9 cm | 80 · 3.0 cm | 73 · 3.0 cm | 73 · 3.0 cm |
| heavy unit l0.7 | 100 · 1.3 cm | 100 · 1.2 cm | 100 · 0.7 cm | 93 · 1.5 cm | 100 · 1.1 cm | 100 · 1.0 cm | 67 · 2.9 cm | 60 · 2.8 cm | 60 · 2.8 cm |
| light unit l0.7 +covis | 93 · 1.9 cm | 100 · 0.9 cm | 100 · 0.6 cm | 93 · 1.7 cm | 100 · 0.9 cm | 100 · 0.9 cm | 80 · 3.1 cm | 87 · 3.1 cm | 87 · 3.1 cm |
| heavy unit l0.7 +covis | 100 · 1.3 cm | 100 · 1.2 cm | 100 · 0.7 cm | 93 · 1.5 cm | 100 · 1.1 cm | 100 · 1.0 cm | 67 · 2.9 cm | 53 · 2.6 cm | 53 · 2.6 cm |
| hloc (top-10, MNN) | 100 · 1.9 cm | 100 · 0.7 cm | 100 · 0.6 cm | 100 · 1.5 cm | 100 · 1.0 cm | 100 · 0.9 cm | 93 · 3.2 cm | 100 · 3.0 cm | 100 · 3.0 cm |

Within (0.25 m, 2 deg) per scene (fountain-P11 of 4 / entry-P10 of 3 / Herz-Jesus-P25 of 8):

| method | day 256 | day 512 | day 1024 | night 256 | night 512 | night 1024 | dark 256 | dark 512 | dark 1024 |
|---|---|---|---|---|---|---|---|---|---|
| local-only | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/6 | 3/3/6 | 3/3/6 |
| local-only +covis | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 2/3/7 | 2/3/7 | 2/3/7 |
| light paper l0.5 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/6 | 3/3/6 | 3/3/6 |
| heavy paper l0.5 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/6 | 3/3/6 | 3/3/6 |
| light paper l0.5 +covis | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 2/3/7 | 2/3/7 | 2/3/7 |
| heavy paper l0.5 +covis | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 2/3/7 | 2/3/7 | 2/3/7 |
| light unit l0.7 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 3/3/6 | 3/2/6 | 3/2/6 |
| heavy unit l0.7 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/7 | 4/3/8 | 4/3/8 | 1/3/6 | 1/2/6 | 1/2/6 |
| light unit l0.7 +covis | 3/3/8 | 4/3/8 | 4/3/8 | 3/3/8 | 4/3/8 | 4/3/8 | 3/2/7 | 3/3/7 | 3/3/7 |
| heavy unit l0.7 +covis | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/7 | 4/3/8 | 4/3/8 | 1/3/6 | 1/1/6 | 1/1/6 |
| hloc (top-10, MNN) | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 4/3/8 | 3/3/8 | 4/3/8 | 4/3/8 |

Mean PnP inliers per query (share of all 2D-3D matches; hloc counts one query keypoint once per
database image it is matched to, so it can exceed the budget):

| method | day 256 | day 512 | day 1024 | night 256 | night 512 | night 1024 | dark 256 | dark 512 | dark 1024 |
|---|---|---|---|---|---|---|---|---|---|
| local-only | 109 (42%) | 229 (45%) | 428 (42%) | 107 (42%) | 195 (38%) | 233 (23%) | 26 (12%) | 25 (9%) | 25 (9%) |
| local-only +covis | 109 (42%) | 229 (45%) | 428 (42%) | 107 (42%) | 195 (38%) | 232 (23%) | 24 (12%) | 25 (9%) | 25 (9%) |
| light paper l0.5 | 108 (42%) | 228 (44%) | 427 (42%) | 106 (42%) | 194 (38%) | 232 (23%) | 26 (13%) | 25 (9%) | 25 (9%) |
| heavy paper l0.5 | 108 (42%) | 229 (45%) | 428 (42%) | 107 (42%) | 195 (38%) | 233 (23%) | 26 (13%) | 25 (9%) | 25 (9%) |
| light paper l0.5 +covis | 108 (42%) | 228 (44%) | 427 (42%) | 106 (41%) | 194 (38%) | 231 (23%) | 25 (12%) | 25 (9%) | 25 (9%) |
| heavy paper l0.5 +covis | 108 (42%) | 229 (45%) | 428 (42%) | 106 (42%) | 194 (38%) | 233 (23%) | 25 (12%) | 25 (9%) | 25 (9%) |
| light unit l0.7 | 103 (40%) | 218 (43%) | 410 (40%) | 100 (39%) | 182 (36%) | 214 (21%) | 22 (11%) | 21 (8%) | 21 (8%) |
| heavy unit l0.7 | 100 (39%) | 211 (41%) | 392 (38%) | 95 (37%) | 171 (33%) | 194 (19%) | 17 (8%) | 16 (6%) | 16 (6%) |
| light unit l0.7 +covis | 101 (39%) | 218 (43%) | 409 (40%) | 98 (38%) | 181 (35%) | 213 (21%) | 21 (10%) | 21 (8%) | 21 (7%) |
| heavy unit l0.7 +covis | 100 (39%) | 211 (41%) | 391 (38%) | 95 (37%) | 171 (33%) | 194 (19%) | 17 (8%) | 15 (5%) | 15 (5%) |
| hloc (top-10, MNN) | 353 (82%) | 772 (86%) | 1364 (88%) | 362 (82%) | 629 (84%) | 704 (81%) | 63 (68%) | 62 (66%) | 62 (66%) |

No localized pose of any method is at the wrong site: the only pose more than 1 m off (of all
1,485 localizations) is light unit l0.7 on one dark query at 512/1024.

Findings. (1) The brief's night-like change and budgets down to 256 do not make local-only fail on
the merged map: 100 % in all six day/night columns, median error 0.7 cm (day 1024) to 1.7 cm
(day 256); night at 1024 keypoints halves its PnP inliers (428 -> 233, inlier share 42 % -> 23 %),
still far above what RANSAC needs. (2) Light and heavy do not beat it anywhere: paper l0.5 is
indistinguishable from local-only (inliers within 2 per query in every column: the truncated VLAD
is 0.115-0.137 in norm against unit-length RootSIFT, so it rarely changes a nearest neighbour),
and unit l0.7 loses 4-10 % of the inliers and one query in 4 of its 12 cells at 256 keypoints
(light +covis day/night 256, heavy with and without the vote night 256). (3) Only the `dark` stress
test (exposure x0.06, noise 8/255: SIFT keeps 206-277 keypoints whatever the budget) breaks
direct matching: local-only 80-87 %, paper l0.5 light/heavy the same, light unit l0.7 73-80 %,
heavy unit l0.7 53-67 % with and without the vote (VLAD puts the top-1 image of 3 of 15 dark
queries in another scene: fountain-P11 0001/0004 -> Herz-Jesus, 0010 -> entry-P10 at 256, entry-P10
0001 -> fountain-P11 instead of fountain 0010 at 512/1024; heavy fuses that image's global and
drops to 1 of 4 fountain queries), while hloc keeps 93-100 % (62 inliers at 66 % vs 25 at 9 %).
(4) The covisibility vote changes no day/night result and moves dark recall by one or two queries
either way (local-only 87 -> 80 at 256, light unit l0.7 73 -> 87 at 512/1024).
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.fuseloc_benchmark import COVIS, INDEX, POSE, ROOT, STRECHA_SCENES  # noqa: E402
from bench.index_localization import CODEBOOK, load_average, set_threads  # noqa: E402
from fuseloc.pipeline.query_encoder import QueryEncoder

logger = logging.getLogger("strecha_hard_queries")

OUT = ROOT / "outputs" / "bench" / "strecha"
CACHE = OUT / "hard-queries"
BUDGETS = (256, 512, 1024)
#: night-like conditions: the brief's `night` and a harsher `dark` stress test (exposure x0.06,
#: read noise 8/255, blur 1 px), to find where the methods break
NIGHT = {
    "night": dict(exposure=0.25, white_balance=(1.2, 1.0, 0.7), gamma=1.8, blur=0.7, noise=4.0),
    "dark": dict(exposure=0.06, white_balance=(1.2, 1.0, 0.7), gamma=1.8, blur=1.0, noise=8.0),
}
CONDITIONS = ("day", *NIGHT)
RESIZE_MAX = 1024
THRESHOLD = (0.25, 2.0)
WRONG_PLACE_M = 1.0
#: (label, codebook fusion tag, variant, covisibility vote)
FUSELOC_METHODS = [
    ("local-only", "fuse-l1-random-0", "light", False),
    ("local-only +covis", "fuse-l1-random-0", "light", True),
    *[(f"{v} {lab}{' +covis' if c else ''}", tag, v, c)
      for lab, tag in (("paper l0.5", "fuse-l0.5-random-0"), ("unit l0.7", "fuse-l0.7-random-0-gunit"))
      for c in (False, True) for v in ("light", "heavy")],
]
HLOC = "hloc (top-10, MNN)"


def night_like(image: np.ndarray, name: str, condition: str = "night", seed: int = 0) -> np.ndarray:
    """`[H x W x 3]` uint8 RGB photo -> the same view as a night-like photo (`NIGHT[condition]`),
    `[H x W x 3]` uint8. Deterministic: the read noise is seeded by `seed` and the image name (crc32)."""
    from fuseloc.pipeline.scene.render import Condition, apply_condition

    linear = (image.astype(np.float32) / 255.0) ** 2.2
    cond = Condition(condition, **NIGHT[condition])
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    return apply_condition(linear, linear, cond, rng)


def query_features(condition: str, budget: int, queries, images_root: Path, global_extractor):
    """{name: (LocalFeatures, global `[G]`)} of every query under `condition` with `budget`
    keypoints; local features cached in a FeatureStore, the VLAD recomputed (cheap)."""
    from fuseloc.core.features import FeatureConfig
    from fuseloc.pipeline.features.registry import get_extractor
    from fuseloc.pipeline.features.resize import resize_max_side, to_original_pixels
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.images import read_image

    config = FeatureConfig(name="sift", max_keypoints=budget, resize_max=RESIZE_MAX)
    store = FeatureStore(CACHE / f"{condition}-{config.tag}")
    extractor = None
    out = {}
    for q in tqdm(queries, desc=f"{condition} k{budget}", leave=False):
        if q.name not in store:
            extractor = extractor or get_extractor(config)
            full = read_image(images_root / q.name)
            # shrink as the extractor would, degrade at that resolution, map keypoints back
            small, scale_xy = resize_max_side(full, RESIZE_MAX)
            if condition in NIGHT:
                small = night_like(small, q.name, condition)
            f = extractor.extract(small)
            store.put(q.name, replace(f, keypoints=to_original_pixels(f.keypoints, scale_xy),
                                      image_size=(full.shape[1], full.shape[0])))
        local = store.get(q.name)
        out[q.name] = (local, global_extractor.extract(None, local))
    return out


def build_localizers(codebooks):
    from fuseloc.jobs.localize_set import _localizer, pipeline_preset
    from fuseloc.pipeline.covisibility import PointVisibility
    from fuseloc.pipeline.localize import Localizer, LocalizerConfig

    localizers = {}
    visibility = {}
    for label, tag, variant, covis in FUSELOC_METHODS:
        cb = codebooks[tag]
        if covis and tag not in visibility:
            visibility[tag] = PointVisibility.from_codebook(cb)
        config = LocalizerConfig(variant=variant, pose=POSE, index=INDEX, covisibility=COVIS if covis else None)
        localizers[label] = Localizer(cb, config=config, visibility=visibility.get(tag))
    vanilla = codebooks["fuse-l1-random-0"]
    base = pipeline_preset("vanilla")
    meta = vanilla.meta["local_features"]
    localizers[HLOC] = _localizer(vanilla, "hloc", None, replace(base.hloc, pose=POSE), base.matcher,
                                  meta["model"], meta["store"])
    return localizers


def scene_of(name: str) -> str:
    return name.split("/")[0]


def run():
    from fuseloc.core.geometry import pose_error
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.queries import read_query_list

    manifest = OUT / "data" / "dataset.json"
    if not manifest.is_file():
        sys.exit(f"{manifest} missing: run bench/fuseloc_benchmark.py --datasets strecha first")
    m = load_manifest(manifest).resolve()
    queries, gt = read_query_list(m.queries), read_poses(m.ground_truth)
    tags = sorted({t for _, t, _, _ in FUSELOC_METHODS})
    codebooks = {t: load_codebook(OUT / CODEBOOK.format(tag=t)) for t in tags}
    vanilla = codebooks["fuse-l1-random-0"]
    global_extractor = QueryEncoder.from_codebook(vanilla).global_extractor
    localizers = build_localizers(codebooks)

    # results[method][(condition, budget)][name] = ((dt, dr) or None if not localized, inliers, matches)
    results = {label: {} for label in localizers}
    # stats[(condition, budget)] = (mean keypoints, queries whose VLAD top-1 is in their own scene)
    stats = {}
    db_scenes = np.array([scene_of(str(n)) for n in vanilla.db_image_names])
    for condition in CONDITIONS:
        for budget in BUDGETS:
            t = time.perf_counter()
            feats = query_features(condition, budget, queries, Path(m.images), global_extractor)
            t_feat = time.perf_counter() - t
            top1 = {n: db_scenes[int(np.argmax(vanilla.db_global @ g))] for n, (_, g) in feats.items()}
            stats[(condition, budget)] = (np.mean([len(f) for f, _ in feats.values()]),
                                          sum(top1[n] == scene_of(n) for n in feats))
            t = time.perf_counter()
            for label, loc in localizers.items():
                cell = results[label][(condition, budget)] = {}
                for q in queries:
                    local, g = feats[q.name]
                    r = loc.localize_features(local, g, q.camera, q.name)
                    err = pose_error(r.cam_from_world, gt[q.name]) if r.localized else None
                    cell[q.name] = (err, r.num_inliers or 0, r.num_matches or 0)
            logger.info("%s k%d: features %.0f s, localization %.0f s (%s)", condition, budget, t_feat,
                        time.perf_counter() - t, load_average())
    return results, stats, queries


def _ok(e) -> bool:
    return e is not None and e[0] <= THRESHOLD[0] and e[1] <= THRESHOLD[1]


def _cm(m: float) -> str:
    return f"{100 * m:.1f} cm" if m < 1 else f"{m:.1f} m"


def format_tables(results, stats, queries) -> str:
    """Five markdown tables (rows: methods; columns: (condition, budget)): recall and median
    centre error, per-scene counts, mean PnP inliers (and their share of the 2D-3D matches),
    poses localized far off."""
    cols = [(c, b) for c in CONDITIONS for b in BUDGETS]
    head = "| method | " + " | ".join(f"{c} {b}" for c, b in cols) + " |\n|---|" + "---|" * len(cols)
    main, scenes, inliers, wrong = [head], [head], [head], [head]
    for label, by_col in results.items():
        cells, scells, icells, wcells = [], [], [], []
        for col in cols:
            runs = by_col[col]
            errs = {n: e for n, (e, _, _) in runs.items()}
            recall = 100.0 * np.mean([_ok(e) for e in errs.values()])
            loc = [e[0] for e in errs.values() if e is not None]
            cells.append(f"{recall:.0f} · {_cm(float(np.median(loc))) if loc else '-'}")
            scells.append("/".join(str(sum(_ok(errs[q.name]) for q in queries if scene_of(q.name) == s))
                                   for s in STRECHA_SCENES))
            inl, mat = (np.array([r[k] for r in runs.values()]) for k in (1, 2))
            icells.append(f"{inl.mean():.0f} ({100 * inl.sum() / max(mat.sum(), 1):.0f}%)")
            wcells.append(f"{sum(e > WRONG_PLACE_M for e in loc)} of {len(loc)}")
        for table, row in ((main, cells), (scenes, scells), (inliers, icells), (wrong, wcells)):
            table.append(f"| {label} | " + " | ".join(row) + " |")
    n = {s: sum(scene_of(q.name) == s for q in queries) for s in STRECHA_SCENES}
    query_stats = [head, "| SIFT keypoints (mean) | " + " | ".join(f"{stats[c][0]:.0f}" for c in cols) + " |",
                   "| VLAD top-1 in the query's scene | " + " | ".join(f"{stats[c][1]}/{len(queries)}" for c in cols) + " |"]
    return "\n".join(["Queries:", "", *query_stats, "",
        f"Recall (%) at ({THRESHOLD[0]:g} m, {THRESHOLD[1]:g} deg) · median camera-centre error of the localized "
        f"queries ({len(queries)} queries per column):", "", *main, "",
        "Within the threshold per scene (" + "/".join(f"{s} of {n[s]}" for s in STRECHA_SCENES) + "):", "",
        *scenes, "", "Mean PnP inliers per query (share of all 2D-3D matches; hloc: of its lifted 2D-2D matches):",
        "", *inliers, "", f"Localized but more than {WRONG_PLACE_M:g} m off (of the localized):", "", *wrong, ""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="FAISS / torch threads (shared machine)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    set_threads(args.threads)
    t = time.perf_counter()
    print(f"before: {load_average()}", flush=True)
    results, stats, queries = run()
    print(f"after: {load_average()}; {time.perf_counter() - t:.0f} s in all\n")
    tables = format_tables(results, stats, queries)
    print(tables)
    (CACHE / "tables.md").write_text(tables, encoding="utf-8")
    print(f"wrote {CACHE / 'tables.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
