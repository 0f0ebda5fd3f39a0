"""`fuseloc batch localize`: localize and score a whole query set on Ray (jobs.batch_localize).

    fuseloc batch localize data/dataset.json --codebook stores/city --localizer heavy --out runs/heavy
    fuseloc batch localize data/dataset.json --codebook map/codebook.npz --localizer light --out runs/light \\
        --features map/features/sift-k512-r640 --global-descriptors map/global-vlad16-sift-k512-r640-queries.npz

Writes results-{label}.txt, records-{label}.parquet, batch.json and (with ground truth)
summary.json into --out; re-running the same command resumes (queries with records are skipped).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from .cli_options import add_localizer_args


def _config(args):
    from dataclasses import replace

    from .batch_localize import BatchConfig
    from .cli_options import localizer_config

    base = BatchConfig(localizer=localizer_config(args))
    localizer = base.localizer
    changes = {k: getattr(args, k) for k in ("batch_size", "extract_actors", "match_actors") if getattr(args, k) is not None}
    if args.actor_cpus is not None:
        changes.update(extract_cpus=args.actor_cpus, match_cpus=args.actor_cpus)
    return replace(base, localizer=localizer, version=args.version, features=args.features,
                   global_descriptors=args.global_descriptors, label=args.label, plots=args.plots, **changes)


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
    lo.add_argument("manifest", metavar="MANIFEST", help="dataset manifest (dataset.json, or its folder)")
    lo.add_argument("--codebook", required=True, metavar="STORE_OR_NPZ", help="codebook store folder or .npz codebook")
    lo.add_argument("--version", default=None, help="codebook store version (default: the latest)")
    add_localizer_args(lo)
    lo.add_argument("--out", required=True, type=Path, help="output folder (records parts, results, summary)")
    lo.add_argument("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS or a local cluster)")
    lo.add_argument("--features", type=Path, default=None, help="precomputed query local features (FeatureStore folder)")
    lo.add_argument("--global-descriptors", type=Path, default=None, help="precomputed query global descriptors (.npz)")
    lo.add_argument("--batch-size", type=int, default=None, help="queries per actor call and records part (default: 8)")
    lo.add_argument("--extract-actors", type=int, default=None, help="feature actors (default: 1)")
    lo.add_argument("--match-actors", type=int, default=None, help="matching + pose actors (default: 1)")
    lo.add_argument("--actor-cpus", type=float, default=None, help="CPUs reserved per actor (default: 1)")
    lo.add_argument("--label", default=None, help="output name (default: the variant, e.g. heavy-ratio0.9)")
    lo.add_argument("--no-resume", action="store_true", help="discard existing records and localize every query")
    lo.add_argument("--plots", action="store_true", help="draw the error CDF and query map")
    lo.set_defaults(func=_localize)
