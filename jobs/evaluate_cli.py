"""`fuseloc evaluate RESULTS GROUND_TRUTH`: score benchmark-format pose results.

Prints the table (precision, medians in cm or m / deg, recall at each threshold), and writes into
the output folder (default: the folder of RESULTS) `summary.json` (see `Evaluation.to_dict`,
plus the inputs and the plot paths), `error_cdf.png` and `query_map.png` (estimated against
true query positions seen from above, over the map with --model; with --records, poses refused
by verification are marked apart from queries without a pose). With records whose poses carry
verification scores, also the precision-recall curve over the score threshold (`score_curve` in
summary.json, `pr_curve.png`). With --3d, `view_3d.html`: the map and the query cameras in an
interactive 3D view, one self-contained file (plotly, the 'viz' extra; `fuseloc view` draws
the same from a model alone).
"""
from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

logger = logging.getLogger(__name__)

SUMMARY_NAME = "summary.json"
CDF_NAME = "error_cdf.png"
QUERY_MAP_NAME = "query_map.png"
PR_CURVE_NAME = "pr_curve.png"
VIEW_3D_NAME = "view_3d.html"


def merge_thresholds(extra: Sequence[Sequence[float]] | None,
                     base: Sequence[tuple[float, float]] | None = None) -> tuple[tuple[float, float], ...]:
    """`base` (default: the benchmark's DEFAULT_THRESHOLDS) plus the user's thresholds,
    duplicates dropped, ordered by metres then degrees."""
    if base is None:
        from ..pipeline.evaluation import DEFAULT_THRESHOLDS as base
    return tuple(sorted({(float(t), float(r)) for t, r in [*base, *(extra or [])]}))


def _write_json(obj, path: Path) -> Path:
    from ..storage.atomic import write_text_atomic

    return write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def evaluate_files(
    results_path: str | Path,
    gt_path: str | Path,
    out_dir: str | Path | None = None,
    records_path: str | Path | None = None,
    thresholds: Sequence[tuple[float, float]] | None = None,
    model_path: str | Path | None = None,
    label: str | None = None,
    plots: bool = True,
    view_3d: bool = False,
) -> Path:
    """Score a benchmark-format results file (`name qw qx qy qz tx ty tz`) against a
    ground-truth pose file of the same format. Queries in the ground truth but not in the
    results are failures. `records_path`: per-query Parquet records (`storage.records`) for
    matches, inliers, timings and verification scores (the precision-recall curve when any
    pose is scored). `model_path`: COLMAP model drawn under the query map.
    `thresholds`: (metres, degrees) pairs, default the benchmark's DEFAULT_THRESHOLDS.
    `plots`: the PNGs; `view_3d`: the interactive 3D view (VIEW_3D_NAME; needs plotly).
    Returns the path of summary.json."""
    from ..pipeline.evaluation import DEFAULT_THRESHOLDS, evaluate, score_curve
    from ..storage.colmap import read_model
    from ..storage.poses import read_poses
    from ..storage.records import read_records

    results_path, gt_path = Path(results_path), Path(gt_path)
    out = Path(out_dir) if out_dir is not None else results_path.parent
    estimates = read_poses(results_path)
    ground_truth = read_poses(gt_path)
    records = read_records(records_path) if records_path is not None else None
    if view_3d:
        from ..pipeline.view_3d import require_plotly

        require_plotly()  # fail before any output
    drawn = plots or view_3d
    model = read_model(model_path) if drawn and model_path is not None else None  # fail before any output
    evaluation = evaluate(estimates, ground_truth, thresholds or DEFAULT_THRESHOLDS, records=records)
    curve = score_curve(records, ground_truth, evaluation.thresholds) if records is not None else None
    label = label or results_path.stem
    out.mkdir(parents=True, exist_ok=True)
    print(evaluation.format_table(label))

    plot_paths = {}
    if drawn:
        from ..pipeline.query_outcomes import query_outcomes

        outcomes = query_outcomes(ground_truth, estimates, records)
    if plots:
        from ..pipeline import viz

        plot_paths["error_cdf"] = str(viz.plot_error_cdf({label: evaluation}, out / CDF_NAME))
        plot_paths["query_map"] = str(viz.plot_query_map({label: outcomes}, out / QUERY_MAP_NAME, model=model))
        if curve is not None:
            plot_paths["pr_curve"] = str(viz.plot_precision_recall({label: curve}, out / PR_CURVE_NAME))
    if view_3d:
        from ..pipeline.view_3d import write_view_3d

        plot_paths["view_3d"] = str(write_view_3d(out / VIEW_3D_NAME, model=model, outcomes=outcomes, label=label))
    summary = {
        "label": label,
        "results": str(results_path),
        "ground_truth": str(gt_path),
        "records": None if records_path is None else str(records_path),
        "model": None if model_path is None else str(model_path),
        "plots": plot_paths,
        **evaluation.to_dict(),
        "score_curve": None if curve is None else curve.to_dict(),
    }
    path = _write_json(summary, out / SUMMARY_NAME)
    logger.info("wrote %s", path)
    return path


def _handler(args) -> int:
    evaluate_files(
        args.results, args.ground_truth, out_dir=args.out, records_path=args.records,
        thresholds=merge_thresholds(args.threshold), model_path=args.model, label=args.label,
        plots=not args.no_plots, view_3d=args.view_3d,
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="score pose results against ground truth (recall, medians, plots)",
        description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path, metavar="RESULTS",
                   help="benchmark-format pose results (name qw qx qy qz tx ty tz per line)")
    p.add_argument("ground_truth", type=Path, metavar="GROUND_TRUTH",
                   help="ground-truth poses (the same format)")
    p.add_argument("--records", type=Path, metavar="PARQUET",
                   help="per-query records (Parquet: matches, inliers and timings in the table)")
    p.add_argument("--threshold", nargs=2, type=float, action="append", metavar=("T_M", "R_DEG"),
                   help="extra recall threshold in metres and degrees, added to the benchmark's "
                        "(0.25 m, 2°), (0.5 m, 5°), (5 m, 10°); repeatable")
    p.add_argument("--model", type=Path, metavar="MODEL",
                   help="COLMAP model of the map (drawn under the query map and in the 3D view)")
    p.add_argument("--label", help="results label (table and plots; default: the RESULTS file stem)")
    p.add_argument("--out", type=Path, help="output folder (default: the folder of RESULTS)")
    p.add_argument("--no-plots", action="store_true", help="write summary.json only (no plots)")
    p.add_argument("--3d", dest="view_3d", action="store_true",
                   help=f"also write the interactive 3D view ({VIEW_3D_NAME}: the map with --model, true and "
                        "estimated query cameras; one self-contained HTML file)")
    p.set_defaults(func=_handler)
