"""`fuseloc demo [OUT]`: local-only against FuseLoc on a city of look-alike facades, in a few minutes.

Renders the `demo` city (`pipeline.scene.presets`: few facade designs, each repeated across the
city, so a facade's local features match several places equally well) into `OUT/scene` unless
it is there, builds the map (SIFT at full size, triangulated from the known database poses;
`DEMO_FEATURES`), the codebooks (VLAD-64 global over the same SIFT descriptors), and localizes
every query with local-only matching (`vanilla`: the fused codebook at lambda = 1) and the
default FuseLoc presets, light and heavy. It prints the comparison table (`format_demo_table`:
recall at (0.25 m, 2 deg) and (5 m, 10 deg), precision of the returned poses, median errors in
metres and degrees) and writes:

    OUT/comparison.txt          that table, then the pipeline's detailed one (inliers, timings)
    OUT/query_map.png           every query camera from above, one panel per method: an arrow
                                from the true position to the estimate, failures marked
    OUT/matches-<preset>.png    the paper's Figure 2 for one day query on which local-only and
                                FuseLoc disagree: the map points each method matched, green where
                                the query's true camera sees them, red where it cannot (a
                                look-alike elsewhere in the city)
    OUT/error_cdf.png           the cumulative error curves
    OUT/view_3d.html            the map and FuseLoc heavy's query cameras in 3D (with plotly)
"""
from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..pipeline.evaluation import Evaluation
    from ..pipeline.query_outcomes import QueryOutcomes

logger = logging.getLogger(__name__)

#: local-only first (the reference), then the default FuseLoc presets
DEMO_PRESETS = ("vanilla", "fuseloc-light", "fuseloc-heavy")
#: what a newcomer reads in the table and the figures
DEMO_LABELS = {"vanilla": "local-only", "fuseloc-light": "FuseLoc light", "fuseloc-heavy": "FuseLoc heavy",
               "fuseloc-light-paper": "FuseLoc light (paper's formula)",
               "fuseloc-heavy-paper": "FuseLoc heavy (paper's formula)"}
SCENE_DIR = "scene"
DEMO_SCENE = "demo"
QUERY_MAP_NAME = "query_map.png"
VIEW_3D_NAME = "view_3d.html"

#: SIFT at full size: on the 320 x 240 city it gives ~2x the verified matches of ALIKED at
#: a fraction of its CPU time (8.5k vs 3.8k over all pairs of the tiny city).
DEMO_FEATURES = {"name": "sift", "max_keypoints": 2048, "resize_max": None}


def label_of(preset: str) -> str:
    return DEMO_LABELS.get(preset, preset)


def _metres(t_m: float, r_deg: float) -> str:
    if math.isnan(t_m):
        return "n/a"
    if math.isinf(t_m):
        return "inf"
    return f"{t_m:.2f} m / {r_deg:.1f}°"


def format_demo_table(evaluations: Mapping[str, Evaluation]) -> str:
    """One row per method: recall (%) at the finest and the coarsest threshold, precision (% of
    the returned poses within PRECISION_THRESHOLD), how many poses it returned and how many of
    them were wrong, and the median errors over all queries and over the returned poses in
    metres and degrees (a failure counts as an infinite error, so the median over all queries
    is "inf" when half of them fail)."""
    from ..pipeline.evaluation import PRECISION_THRESHOLD, threshold_label

    heads = ["method", "recall " + threshold_label(0.25, 2), "recall " + threshold_label(*PRECISION_THRESHOLD),
             "precision", "returned", "wrong", "median error (all)", "median error (returned)"]
    rows = []
    for label, e in evaluations.items():
        fine = dict(zip(e.thresholds, e.recall_percent))
        rows.append([
            label, f"{fine[(0.25, 2.0)]:.1f}", f"{fine[PRECISION_THRESHOLD]:.1f}",
            "n/a" if math.isnan(e.precision) else f"{100 * e.precision:.1f}",
            f"{e.num_localized}/{e.num_queries}", str(e.num_wrong),
            _metres(e.median_translation_error_m, e.median_rotation_error_deg),
            _metres(e.median_translation_error_localized_m, e.median_rotation_error_localized_deg),
        ])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    note = ("recall: % of all queries within (metres, degrees) of the truth; precision: % of the returned "
            f"poses within {threshold_label(*PRECISION_THRESHOLD)} (wrong: the others)")
    return "\n".join([line(heads), line(["-" * w for w in widths]), *(line(r) for r in rows), note])


def figure_query(outcomes: Mapping[str, QueryOutcomes], reference: str) -> tuple[str, str] | None:
    """(query, FuseLoc preset) for the Figure-2 picture: a day query that local-only
    (`reference`) gets wrong and a FuseLoc preset gets right, else one either of them gets
    right and the other not; the smallest FuseLoc error first. None when no day query differs."""
    from ..pipeline.query_outcomes import RIGHT, WRONG

    ref = outcomes[reference]
    day = [i for i, n in enumerate(ref.names) if "/day/" in n] or list(range(ref.num_queries))
    for want_ref, want_fl in ((WRONG, RIGHT), (None, RIGHT), (RIGHT, None)):
        best = None
        for preset, o in outcomes.items():
            if preset == reference:
                continue
            for i in day:
                a, b = ref.kinds[i], o.kinds[i]
                if (a == RIGHT) == (b == RIGHT):
                    continue
                if (want_ref and a != want_ref) or (want_fl and b != want_fl):
                    continue
                key = (o.translation_errors_m[i] if b == RIGHT else ref.translation_errors_m[i], ref.names[i])
                if best is None or key < best[0]:
                    best = (key, ref.names[i], preset)
        if best is not None:
            return best[1], best[2]
    return None


def _pose_words(o: QueryOutcomes, i: int) -> str:
    from ..pipeline.query_outcomes import NO_POSE, REJECTED

    if o.kinds[i] in (REJECTED, NO_POSE):
        return "no pose returned" if o.kinds[i] == NO_POSE else "pose refused by verification"
    return f"pose {_metres(o.translation_errors_m[i], o.rotation_errors_deg[i])} from the truth ({o.kinds[i]})"


def run_demo(out_dir: str | Path = "outputs/demo", scene: str = DEMO_SCENE, seed: int = 0,
             presets: Sequence[str] = DEMO_PRESETS, feature_overrides: dict | None = None) -> Path:
    """Run the demo into `out_dir`; returns the path of comparison.txt. `presets`: pipeline
    presets, the first one the reference the others are compared with in the figures;
    `feature_overrides` (e.g. {"max_keypoints": 256}) change the local features of every preset
    (tests)."""
    from ..pipeline.evaluation import Evaluation, format_comparison
    from ..pipeline.localize import Localizer
    from ..pipeline.query_outcomes import query_outcomes
    from ..pipeline.scene import make_scene
    from ..pipeline.viz import plot_error_cdf, plot_matched_points, plot_query_map
    from ..storage.codebook_file import load_codebook, read_global_descriptors
    from ..storage.colmap import read_model
    from ..storage.feature_store import FeatureStore
    from ..storage.images import read_image
    from ..storage.manifest import load_manifest
    from ..storage.poses import read_poses
    from ..storage.queries import read_query_list
    from ..storage.records import read_records
    from .localize_set import FEATURES_DIR, global_path, pipeline_preset, run_pipeline

    out = Path(out_dir)
    manifest_path = out / SCENE_DIR / "dataset.json"
    if manifest_path.is_file():
        logger.info("demo: reusing the rendered scene %s", manifest_path)
    else:
        make_scene(out / SCENE_DIR, preset=scene, seed=seed)
    m = load_manifest(manifest_path).check().resolve()
    gt = read_poses(m.ground_truth)

    evaluations, runs, outcomes = {}, {}, {}
    for name in presets:
        logger.info("demo: localizing the queries with %s (%s)", label_of(name), name)
        config = pipeline_preset(name).with_feature(**{**DEMO_FEATURES, **(feature_overrides or {})})
        summary = json.loads(Path(run_pipeline(m, config, out, run_dir=out / name, plots=False)).read_text())
        evaluations[name] = Evaluation.from_dict(summary)
        outcomes[name] = query_outcomes(gt, records=read_records(summary["records"]))
        runs[name] = (config, json.loads((out / name / "config.json").read_text()))

    labelled = {label_of(n): e for n, e in evaluations.items()}
    table = format_demo_table(labelled)
    print(table)
    comparison = out / "comparison.txt"
    comparison.write_text(f"scene {getattr(scene, 'name', scene)} seed {seed}: {m.name}, "
                          f"{evaluations[presets[0]].num_queries} queries\n{table}\n\ndetails:\n"
                          f"{format_comparison(labelled)}\n", encoding="utf-8")
    plot_error_cdf(labelled, out / "error_cdf.png", title=f"FUSELOC demo: {m.name}")
    model = read_model(runs[presets[0]][1]["model"])
    plot_query_map({label_of(n): o for n, o in outcomes.items()}, out / QUERY_MAP_NAME, model=model)

    chosen = figure_query(outcomes, presets[0]) if len(presets) > 1 else None
    if chosen is None:
        logger.warning("demo: no day query on which %s and FuseLoc differ: no Figure-2 picture", label_of(presets[0]))
    else:
        query, other = chosen
        queries = {q.name: q for q in read_query_list(m.queries)}
        image = read_image(m.images / query)
        i = outcomes[presets[0]].names.index(query)
        for name in (presets[0], other):
            config, run = runs[name]
            local = FeatureStore(out / FEATURES_DIR / config.feature.tag).get(query)
            qglobal = read_global_descriptors(global_path(out, config.global_descriptor, "queries")).as_dict()[query]
            localizer = Localizer(load_codebook(run["codebook"]), config=config.localizer)
            keypoints, points3D = localizer.matches(local, qglobal, queries[query].camera, query)
            plot_matched_points(
                image, queries[query].camera, gt[query], points3D, out / f"matches-{name}.png", keypoints=keypoints,
                title=f"{label_of(name)} on {query}: {_pose_words(outcomes[name], i)}\n"
                      "dots: query keypoints matched to map points; green: inside the true camera's view\n"
                      "(the right place), red: outside it (a look-alike elsewhere); top right: % green")
    from ..core.errors import MissingDependencyError
    from ..pipeline.view_3d import write_view_3d

    shown = presets[-1]
    try:
        write_view_3d(out / VIEW_3D_NAME, model=model, outcomes=outcomes[shown], label=label_of(shown))
    except MissingDependencyError as e:  # the viz extra (plotly) is optional; say what is left out
        logger.warning("demo: no %s: %s", VIEW_3D_NAME, e)
    logger.info("demo written to %s (comparison.txt, %s, matches-*.png, error_cdf.png, %s)",
                out, QUERY_MAP_NAME, VIEW_3D_NAME)
    return comparison
