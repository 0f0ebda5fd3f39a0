"""`fuseloc localize`: localize a dataset's queries against a codebook (.npz, store or URL).

    fuseloc localize data/fountain/dataset.json runs/fountain/codebook-....npz --localizer heavy --out runs/fountain/heavy
    fuseloc localize data/city/dataset.json stores/city --version v000003 --localizer light-fast --out runs/city
"""
from __future__ import annotations

from .cli_options import (
    add_feature_dir_arg,
    add_hloc_args,
    add_localizer_args,
    add_manifest_arg,
    add_version_arg,
    method_configs,
)


def _localize(args) -> int:
    from .localize_set import localize_queries

    method, localizer, hloc, matcher = method_configs(args)
    path = localize_queries(args.manifest, args.codebook, localizer, args.out, method, version=args.version,
                            feature_dir=args.feature_dir, global_dir=args.global_dir, hloc_config=hloc,
                            matcher_config=matcher)
    print(path)
    return 0


def register(subparsers) -> None:
    lo = subparsers.add_parser("localize", help="localize a dataset's queries against a codebook")
    add_manifest_arg(lo)
    lo.add_argument("codebook", metavar="CODEBOOK",
                    help="codebook: a .npz file, a store folder or a store URL (s3://...)")
    add_version_arg(lo)
    add_localizer_args(lo, variants=("light", "heavy", "hloc"))
    add_hloc_args(lo)
    add_feature_dir_arg(lo, "the queries'; default: the codebook's folder/features")
    lo.add_argument("--global-dir", default=None, metavar="DIR",
                    help="folder of the query global descriptors (global-TAG-queries.npz; default: the codebook's "
                         "folder)")
    lo.add_argument("--out", required=True, help="output folder (results-*.txt, records-*.parquet)")
    lo.set_defaults(func=_localize)
