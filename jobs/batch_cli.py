"""`fuseloc batch localize`: localize and score a whole query set on Ray (jobs.batch_localize).

    fuseloc batch localize data/dataset.json --codebook stores/city --localizer heavy --out runs/heavy
    fuseloc batch localize data/dataset.json --codebook map/codebook.npz --localizer light --out runs/light \\
        --feature-dir map/features/sift-k512-r640 --global-descriptors map/global-vlad16-sift-k512-r640-queries.npz
    fuseloc batch localize data/dataset.json --codebook stores/city --variant hloc --out runs/hloc   # the baseline

Writes results-{label}.txt, records-{label}.parquet, batch.json and (with ground truth)
summary.json into --out; re-running the same command resumes (queries with records are skipped).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from .cli_options import (
    add_feature_dir_arg,
    add_hloc_args,
    add_localizer_args,
    add_manifest_arg,
    add_ray_args,
    add_version_arg,
    method_configs,
    renamed,
)


def _config(args):
    from dataclasses import replace

    from .batch_localize import BatchConfig

    method, localizer, hloc, matcher = method_configs(args)
    base = BatchConfig(localizer=localizer, method=method, hloc=hloc, matcher=matcher)
    changes = {k: getattr(args, k) for k in ("batch_size", "extract_actors", "match_actors") if getattr(args, k) is not None}
    if args.actor_cpus is not None:
        changes.update(extract_cpus=args.actor_cpus, match_cpus=args.actor_cpus)
    features = Path(args.feature_dir) if args.feature_dir is not None else None
    return replace(base, localizer=localizer, version=args.version, features=features,
                   global_descriptors=args.global_descriptors, label=args.label, plots=not args.no_plots, **changes)


def _localize(args) -> int:
    from .batch_localize import localize_batch

    path = localize_batch(args.manifest, args.codebook, _config(args), args.out, address=args.address,
                            resume=not args.no_resume)
    print(path)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("batch", help="batch localization of whole query sets on Ray",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="batch_command", metavar="SUBCOMMAND", required=True)
    lo = sub.add_parser("localize", help="localize and score a query set (Ray Data, resumable)")
    add_manifest_arg(lo)
    lo.add_argument("--codebook", required=True,
                    help="codebook: a .npz file, a store folder or a store URL (s3://...)")
    add_version_arg(lo)
    add_localizer_args(lo, variants=("light", "heavy", "hloc"))
    add_hloc_args(lo)
    lo.add_argument("--out", required=True, type=Path, help="output folder (records parts, results, summary)")
    add_ray_args(lo, local_cluster=False, modules=("ray", "ray.data"))
    add_feature_dir_arg(lo, "the queries', precomputed; default: extracted by the feature actors")
    renamed(lo, "--features", "--feature-dir")
    lo.add_argument("--global-descriptors", type=Path, default=None, metavar="NPZ",
                    help="global descriptors file (.npz; the queries', precomputed; default: computed by the "
                         "feature actors)")
    lo.add_argument("--batch-size", type=int, default=None, metavar="N",
                    help="queries per actor call and records part (default: 8)")
    lo.add_argument("--extract-actors", type=int, default=None, metavar="N", help="feature actors (default: 1)")
    lo.add_argument("--match-actors", type=int, default=None, metavar="N", help="matching + pose actors (default: 1)")
    lo.add_argument("--actor-cpus", type=float, default=None, metavar="N", help="CPUs reserved per actor (default: 1)")
    lo.add_argument("--label", default=None,
                    help="results label (output names results-LABEL.txt, records-LABEL.parquet; default: the "
                         "variant, e.g. heavy-ratio0.9)")
    lo.add_argument("--no-resume", action="store_true", help="discard existing records and localize every query")
    lo.add_argument("--no-plots", action="store_true", help="write summary.json only (no plots)")
    renamed(lo, "--plots", "--no-plots", message="--plots is gone: plots are drawn by default (as by run and "
                                                  "evaluate); --no-plots turns them off")
    lo.set_defaults(func=_localize)
