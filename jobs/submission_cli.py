"""`fuseloc submission ...`: benchmark result files (visuallocalization.net) and Cambridge's table.

    fuseloc submission write aachen outputs/aachen/results-light.txt --method fuseloc-light --out submissions/
    fuseloc submission merge-cmu outputs/cmu/slice*/results-light.txt --out submissions/cmu.txt
    fuseloc submission cambridge data/cambridge --results light=outputs/cambridge/{scene}/results-light.txt
"""
from __future__ import annotations

import argparse

from .cli_options import add_benchmark_arg


def register(subparsers) -> None:
    """`fuseloc submission ...`: benchmark result files and Cambridge's table."""
    parser = subparsers.add_parser("submission", help="benchmark result files (visuallocalization.net), Cambridge table")
    sub = parser.add_subparsers(dest="submission_command", metavar="ACTION", required=True)

    w = sub.add_parser("write", help="a result pose list -> the benchmark's file (names as it expects)")
    add_benchmark_arg(w)
    w.add_argument("results", metavar="RESULTS",
                   help="benchmark-format pose results (name qw qx qy qz tx ty tz; the dataset's query names)")
    w.add_argument("--method", required=True, help="method name in the submission's file name, e.g. fuseloc-light")
    w.add_argument("--out", required=True, help="output folder")
    w.set_defaults(func=_write)

    m = sub.add_parser("merge-cmu", help="per-slice CMU result files -> one submission with basenames")
    m.add_argument("results", nargs="+", metavar="RESULTS",
                   help="benchmark-format pose results (one file per slice)")
    m.add_argument("--out", required=True, help="output file (the merged submission)")
    m.set_defaults(func=_merge_cmu)

    c = sub.add_parser("cambridge", help="median errors per scene and their average, as in the paper's table")
    c.add_argument("datasets", metavar="DATASETS", help="folder of prepared scenes (DATASETS/<scene>/dataset.json)")
    c.add_argument("--results", nargs="+", required=True, metavar="METHOD=PATTERN",
                   help="benchmark-format pose results (one file pattern per method; {scene} in PATTERN is "
                        "replaced by each scene name)")
    c.set_defaults(func=_cambridge)


def _write(args: argparse.Namespace) -> int:
    from ..storage.poses import read_poses
    from ..storage.submission import submission_path, write_submission

    print(write_submission(args.benchmark, read_poses(args.results), submission_path(args.benchmark, args.out, args.method)))
    return 0


def _merge_cmu(args: argparse.Namespace) -> int:
    from ..storage.submission import merge_cmu_slices

    print(merge_cmu_slices(args.results, args.out))
    return 0


def _cambridge(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..core.errors import ConfigError
    from ..pipeline.cambridge_table import evaluate_cambridge_files, format_cambridge_table

    root = Path(args.datasets)
    scenes = sorted(p.parent.name for p in root.glob("*/dataset.json"))
    if not scenes:
        raise ConfigError(f"no prepared scenes (*/dataset.json) in {root}")
    rows = {}
    for spec in args.results:
        method, sep, pattern = spec.partition("=")
        if not sep or not method or "{scene}" not in pattern:
            raise ConfigError(f"--results takes METHOD=PATTERN with {{scene}} in PATTERN, got {spec!r}")
        rows[method] = evaluate_cambridge_files({s: pattern.format(scene=s) for s in scenes},
                                                {s: root / s / "dataset.json" for s in scenes})
    print(format_cambridge_table(rows))
    return 0
