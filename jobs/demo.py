"""`fuseloc demo [OUT]`: the whole method on the embedded city, in a few minutes on two cores.

Renders the `tiny` city (or another scene preset) into `OUT/scene` unless it is there, builds
the map (SIFT at full size, triangulated from the known database poses; `DEMO_FEATURES`), the
fused codebooks (VLAD-64 global over the same SIFT descriptors), localizes every
query (day and night) with FUSELOC light and heavy (the default fusion), heavy with the paper's
literal formula, and the local-only (vanilla) codebook, then prints the comparison table and writes
`OUT/comparison.txt`, `OUT/error_cdf.png` and, for one night query, the paper's Figure 2 for
each method (`OUT/matches-<preset>.png`: matched map points inside / outside the query's
ground-truth frustum).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Sequence

logger = logging.getLogger(__name__)

DEMO_PRESETS = ("vanilla", "fuseloc-light", "fuseloc-heavy", "fuseloc-heavy-paper")
SCENE_DIR = "scene"


def _figure_query(names: Sequence[str]) -> str:
    """A night query when there is one (where fusion matters most), else the first."""
    night = [n for n in names if "/night/" in n]
    return (night or list(names))[0]


#: SIFT at full size: on the 320 x 240 tiny city it gives ~2x the verified matches of ALIKED at
#: a fraction of its CPU time (8.5k vs 3.8k over all pairs).
DEMO_FEATURES = {"name": "sift", "max_keypoints": 2048, "resize_max": None}


def run_demo(out_dir: str | Path = "outputs/demo", scene: str = "tiny", seed: int = 0,
             presets: Sequence[str] = DEMO_PRESETS, feature_overrides: dict | None = None) -> Path:
    """Run the demo into `out_dir`; returns the path of comparison.txt. `feature_overrides`
    (e.g. {"max_keypoints": 256}) change the local features of every preset (tests)."""
    from ..pipeline.evaluation import Evaluation, format_comparison
    from ..pipeline.localize import Localizer
    from ..pipeline.scene import make_scene
    from ..pipeline.viz import plot_error_cdf, plot_matched_points
    from ..storage.codebook_file import load_codebook, read_global_descriptors
    from ..storage.feature_store import FeatureStore
    from ..storage.images import read_image
    from ..storage.manifest import load_manifest
    from ..storage.poses import read_poses
    from ..storage.queries import read_query_list
    from .localize_set import FEATURES_DIR, global_path, pipeline_preset, run_pipeline

    out = Path(out_dir)
    manifest_path = out / SCENE_DIR / "dataset.json"
    if manifest_path.is_file():
        logger.info("demo: reusing the rendered scene %s", manifest_path)
    else:
        make_scene(out / SCENE_DIR, preset=scene, seed=seed)
    m = load_manifest(manifest_path).check().resolve()

    evaluations, runs = {}, {}
    for name in presets:
        config = pipeline_preset(name).with_feature(**{**DEMO_FEATURES, **(feature_overrides or {})})
        summary = run_pipeline(m, config, out, run_dir=out / name, plots=False)
        evaluations[name] = Evaluation.from_dict(json.loads(Path(summary).read_text()))
        runs[name] = (config, json.loads((out / name / "config.json").read_text())["codebook"])

    table = format_comparison(evaluations)
    print(table)
    comparison = out / "comparison.txt"
    comparison.write_text(f"scene {scene} seed {seed}: {m.name}\n{table}\n", encoding="utf-8")
    plot_error_cdf(evaluations, out / "error_cdf.png", title=f"FUSELOC demo: {m.name}")

    queries = {q.name: q for q in read_query_list(m.queries)}
    gt = read_poses(m.ground_truth)
    query = _figure_query(sorted(queries))
    image = read_image(m.images / query)
    for name, (config, codebook_file) in runs.items():
        if config.method != "fuseloc":
            continue
        codebook = load_codebook(codebook_file)
        local = FeatureStore(out / FEATURES_DIR / config.feature.tag).get(query)
        qglobal = read_global_descriptors(global_path(out, config.global_descriptor, "queries")).as_dict()[query]
        keypoints, points3D = Localizer(codebook, config=config.localizer).matches(local, qglobal, queries[query].camera, query)
        plot_matched_points(image, queries[query].camera, gt[query], points3D, out / f"matches-{name}.png",
                            keypoints=keypoints, title=f"{name}: {query}")
    logger.info("demo written to %s (comparison.txt, error_cdf.png, matches-*.png)", out)
    return comparison
