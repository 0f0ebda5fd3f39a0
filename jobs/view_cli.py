"""`fuseloc view MODEL --out FILE.html`: a map, and optionally its localized queries, in an
interactive 3D view (one self-contained HTML file: plotly with its JavaScript embedded, so it
opens offline; needs the 'viz' extra).

    fuseloc view outputs/city/map-.../model --out map.html
    fuseloc view MODEL --results results.txt --records records.parquet --ground-truth gt.txt --out view.html

With --ground-truth the true query cameras are drawn, and estimated ones are coloured by their
position error with a line from truth to estimate; --records adds poses refused by verification
and the scores in the hover text. `fuseloc evaluate --3d` writes the same view beside its table.
"""
from __future__ import annotations

import logging
from pathlib import Path

logger = logging.getLogger(__name__)


def write_view(model_path: str | Path, out: str | Path, results_path: str | Path | None = None,
               records_path: str | Path | None = None, gt_path: str | Path | None = None,
               max_points: int | None = None, label: str | None = None) -> Path:
    """Read the COLMAP model and the optional pose files, and write the 3D view to `out` (an
    .html file); returns it. Every input is read, and every query name checked against the
    ground truth, before anything is written."""
    from ..core.errors import ConfigError
    from ..pipeline.query_outcomes import query_outcomes
    from ..pipeline.view_3d import MAX_VIEW_POINTS, require_plotly, write_view_3d
    from ..storage.colmap import read_model
    from ..storage.poses import read_poses
    from ..storage.records import read_records

    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder; give the HTML file to write (e.g. {out / 'view.html'})")
    if max_points is not None and max_points < 0:
        raise ConfigError(f"--max-points must be >= 0, got {max_points}")
    require_plotly()
    model = read_model(model_path)
    estimates = read_poses(results_path) if results_path is not None else None
    records = read_records(records_path) if records_path is not None else None
    ground_truth = read_poses(gt_path) if gt_path is not None else None
    outcomes = (query_outcomes(ground_truth, estimates, records)
                if any(x is not None for x in (estimates, records, ground_truth)) else None)
    return write_view_3d(out, model=model, outcomes=outcomes,
                         max_points=MAX_VIEW_POINTS if max_points is None else max_points, label=label)


def _handler(args) -> int:
    print(write_view(args.model, args.out, results_path=args.results, records_path=args.records,
                     gt_path=args.ground_truth, max_points=args.max_points, label=args.label))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="a map and its localized queries in an interactive 3D view (one HTML file)",
        description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, metavar="MODEL", help="COLMAP model of the map (a folder, binary or text)")
    p.add_argument("--results", type=Path, default=None, metavar="FILE",
                   help="benchmark-format pose results (name qw qx qy qz tx ty tz per line; default: none)")
    p.add_argument("--records", type=Path, metavar="PARQUET",
                   help="per-query records (Parquet: refused poses, scores and failure reasons in the hover text)")
    p.add_argument("--ground-truth", type=Path, default=None, metavar="FILE",
                   help="ground-truth poses (of the queries: name qw qx qy qz tx ty tz, cam_from_world; default: none)")
    p.add_argument("--max-points", type=int, default=None, metavar="N",
                   help="map points drawn at most (a seeded random subset; default: 50000)")
    p.add_argument("--label", help="results label (the view's title, before the counts; default: none)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.html", help="output HTML file")
    p.set_defaults(func=_handler)
