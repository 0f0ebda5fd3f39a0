"""Benchmark datasets and submissions on the command line.

    fuseloc dataset check aachen datasets/aachen_v1.1           # what is missing or malformed
    fuseloc dataset prepare aachen datasets/aachen_v1.1 --out data/aachen
    fuseloc submission write aachen outputs/aachen/results-light.txt --method fuseloc-light --out submissions/
    fuseloc submission merge-cmu outputs/cmu/slice*/results-light.txt --out submissions/cmu.txt
    fuseloc submission cambridge data/cambridge --results light=outputs/cambridge/{scene}/results-light.txt

`dataset check` exits 2 with the list of problems, 0 with a summary of counts. The `dataset`
parser itself belongs to jobs/dataset_cli.py, which calls `register_subcommands`.
"""
from __future__ import annotations

import argparse

from ..storage.datasets import DATASET_NAMES


def register_subcommands(dataset_subparsers) -> None:
    """Add `check` and `prepare` to the `fuseloc dataset` subparsers."""
    chk = dataset_subparsers.add_parser("check", help="inspect a benchmark download: what is missing or malformed",
                                        description="Exit 0 with a summary of counts, or 2 with every problem found.")
    _add_benchmark_arg(chk)
    chk.add_argument("root", metavar="ROOT", help="root folder of the benchmark's download")
    _add_options(chk)
    chk.set_defaults(func=_check)

    prep = dataset_subparsers.add_parser("prepare", help="benchmark download -> FuseLoc dataset(s) (dataset.json)",
                                         description="Checks the download first; writes one dataset per Cambridge "
                                                     "scene or CMU slice (OUT/<scene>/, OUT/slice<N>/).")
    _add_benchmark_arg(prep)
    prep.add_argument("root", metavar="ROOT", help="root folder of the benchmark's download")
    prep.add_argument("--out", required=True, help="output folder")
    _add_options(prep)
    prep.set_defaults(func=_prepare)


def _add_benchmark_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("benchmark", choices=DATASET_NAMES, metavar="BENCHMARK",
                   help=f"benchmark dataset: {', '.join(DATASET_NAMES)}")


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", nargs="+", default=None, metavar="SCENE",
                   help="scene names (cambridge only; default: every scene folder found)")
    p.add_argument("--hloc-dir", default=None, metavar="DIR",
                   help="folder of hloc's models (cambridge only; default: "
                        "ROOT/CambridgeLandmarks_Colmap_Retriangulated_1024px)")
    p.add_argument("--slices", nargs="+", type=int, default=None, metavar="N",
                   help="slice numbers (cmu only; default: every slice folder)")


def _options(args: argparse.Namespace) -> dict:
    from ..core.errors import ConfigError

    given = {"scenes": args.scenes, "hloc_dir": args.hloc_dir, "slices": args.slices}
    allowed = {"cambridge": {"scenes", "hloc_dir"}, "cmu": {"slices"}}.get(args.benchmark, set())
    wrong = [k for k, v in given.items() if v is not None and k not in allowed]
    if wrong:
        raise ConfigError(f"--{wrong[0].replace('_', '-')} does not apply to {args.benchmark}")
    return {k: v for k, v in given.items() if v is not None}


def _check(args: argparse.Namespace) -> int:
    from ..storage.datasets import check_dataset

    report = check_dataset(args.benchmark, args.root, **_options(args))
    report.raise_for_problems()  # DatasetCheckError -> exit 2 with the list
    print(report.summary())
    return 0


def _prepare(args: argparse.Namespace) -> int:
    from ..storage.datasets import prepare_dataset

    for path in prepare_dataset(args.benchmark, args.root, args.out, **_options(args)):
        print(path)
    return 0


def register(subparsers) -> None:
    """`fuseloc submission ...`: benchmark result files and Cambridge's table."""
    parser = subparsers.add_parser("submission", help="benchmark result files (visuallocalization.net), Cambridge table")
    sub = parser.add_subparsers(dest="submission_command", metavar="ACTION", required=True)

    w = sub.add_parser("write", help="a result pose list -> the benchmark's file (names as it expects)")
    _add_benchmark_arg(w)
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
