"""`fuseloc global extract | localize | run | demo`: the end-to-end pipeline (`fuseloc codebook`
is jobs/codebook_cli.py).

    fuseloc run data/fountain/dataset.json --preset fuseloc-heavy --out runs/fountain
    fuseloc run data/fountain/dataset.json --preset vanilla --out runs/fountain    # reuses the caches
    fuseloc global extract data/fountain/dataset.json --preset vlad-aliked-64 --names db --out runs/fountain
    fuseloc localize data/fountain/dataset.json runs/fountain/codebook-....npz --variant heavy --out runs/fountain/heavy
    fuseloc demo [OUT]

Presets of `run` (`fuseloc run --list-presets`) map to (feature, global, fusion, localizer)
configurations in one table, `jobs.localize_set.PIPELINE_PRESETS`; the flags override parts.
"""
from __future__ import annotations

import logging

from .cli_options import (
    add_fusion_args,
    add_local_feature_args,
    add_localizer_args,
    feature_overrides,
    fusion_from_args,
    localizer_config,
)

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- handlers


def _global_extract(args) -> int:
    from ..core.features import FeatureConfig
    from ..pipeline.global_features.registry import global_config
    from .localize_set import extract_global, vlad_for

    config = global_config(args.preset)
    overrides = feature_overrides(args)
    if config.name == "vlad" and overrides:  # VLAD over the local features named by the flags
        base = FeatureConfig(config.local, config.local_max_keypoints, config.resize_max)
        config = vlad_for(FeatureConfig(**{**base.__dict__, **overrides}), config.num_clusters)
    path = extract_global(args.manifest, config, args.out, names=args.names, feature_dir=args.feature_dir,
                          overwrite=args.overwrite)
    print(path)
    return 0


def _localize(args) -> int:
    from dataclasses import replace

    from ..pipeline.hloc_baseline import HierarchicalConfig
    from ..pipeline.matchers import MatcherConfig
    from .localize_set import localize_queries

    method = "hloc" if args.variant == "hloc" else "fuseloc"
    localizer = localizer_config(args)
    hloc = HierarchicalConfig(num_retrieved=args.num_retrieved, pose=localizer.pose)
    if method == "hloc":
        localizer = replace(localizer, variant="light")
    path = localize_queries(args.manifest, args.codebook, localizer, args.out, method, version=args.version,
                            feature_dir=args.feature_dir, global_dir=args.global_dir, hloc_config=hloc,
                            matcher_config=MatcherConfig(args.matcher))
    print(path)
    return 0


def _run(args) -> int:
    from dataclasses import replace

    from .localize_set import PIPELINE_PRESETS, pipeline_preset, run_pipeline

    if args.list_presets:
        for name, c in PIPELINE_PRESETS.items():
            print(f"{name:<20} {c.method:<8} {c.label:<16} {c.feature.tag:<24} {c.fusion.tag}")
        return 0
    if args.manifest is None or args.out is None:
        from ..core.errors import ConfigError

        raise ConfigError("fuseloc run needs MANIFEST and --out DIR")
    config = pipeline_preset(args.preset)
    overrides = feature_overrides(args)
    if overrides:
        config = config.with_feature(**overrides)
    if args.num_clusters is not None and config.global_descriptor.name == "vlad":
        config = replace(config, global_descriptor=replace(config.global_descriptor, num_clusters=args.num_clusters))
    localizer = localizer_config(args, base=config.localizer)
    config = replace(config, fusion=fusion_from_args(config.fusion, args), localizer=localizer,
                     hloc=replace(config.hloc, pose=localizer.pose))
    print(run_pipeline(args.manifest, config, args.out, triangulate=not args.no_triangulate, plots=not args.no_plots))
    return 0


def _demo(args) -> int:
    from .demo import run_demo

    print(run_demo(args.out, scene=args.scene, seed=args.seed))
    return 0


# ----------------------------------------------------------------------------- parsers


def register(subparsers) -> None:
    g = subparsers.add_parser("global", help="global (place-recognition) descriptors of a dataset")
    gsub = g.add_subparsers(dest="global_command", metavar="ACTION", required=True)
    ge = gsub.add_parser("extract", help="database or query global descriptors -> global-TAG-SET.npz",
                         description="For the database, a method fitted on it (VLAD vocabulary, PCA) is fitted "
                                     "and its state stored; queries use the database file's state.")
    ge.add_argument("manifest", help="dataset manifest (dataset.json, or its folder)")
    ge.add_argument("--preset", default="vlad-aliked-64", help="global descriptor preset (default: vlad-aliked-64)")
    ge.add_argument("--names", default="db", choices=["db", "queries"], help="which images (default: db)")
    ge.add_argument("--out", required=True, help="output folder")
    ge.add_argument("--feature-dir", default=None, help="local features folder for VLAD (default: OUT/features)")
    ge.add_argument("--overwrite", action="store_true", help="recompute even if the file exists")
    add_local_feature_args(ge, feature=None, resize_max=None)
    ge.set_defaults(func=_global_extract)

    lo = subparsers.add_parser("localize", help="localize a dataset's queries against a codebook")
    lo.add_argument("manifest", help="dataset manifest (dataset.json, or its folder)")
    lo.add_argument("codebook", help="codebook: a .npz, a store folder or a store URL (s3://...)")
    lo.add_argument("--version", default=None, help="codebook store version (default: the latest)")
    add_localizer_args(lo, variants=("light", "heavy", "hloc"))
    lo.add_argument("--num-retrieved", type=int, default=10, help="hloc: database images matched (default: 10)")
    lo.add_argument("--matcher", default="mnn", help="hloc: 2D-2D matcher, mnn or lightglue (default: mnn)")
    lo.add_argument("--feature-dir", default=None, help="query local features (default: the codebook's folder/features)")
    lo.add_argument("--global-dir", default=None, help="query global descriptors (default: the codebook's folder)")
    lo.add_argument("--out", required=True, help="output folder for results-*.txt and records-*.parquet")
    lo.set_defaults(func=_localize)

    r = subparsers.add_parser("run", help="the whole chain: map, globals, codebook, localize, evaluate",
                              description="Triangulates the map when its model has no points, extracts the "
                                          "database globals, builds the codebook, localizes the queries and "
                                          "scores them. Caches in --out are shared by every preset run there.")
    r.add_argument("manifest", nargs="?", help="dataset manifest (dataset.json, or its folder)")
    r.add_argument("--preset", default="fuseloc-heavy", help="pipeline preset (default: fuseloc-heavy; --list-presets)")
    r.add_argument("--out", default=None, help="output folder (caches + one subfolder per configuration)")
    r.add_argument("--list-presets", action="store_true", help="print the presets and exit")
    r.add_argument("--no-triangulate", action="store_true", help="fail instead of triangulating a model without points")
    r.add_argument("--no-plots", action="store_true", help="write summary.json only")
    r.add_argument("--num-clusters", type=int, default=None, help="VLAD vocabulary size (default: the preset's)")
    add_localizer_args(r, preset=None)
    add_local_feature_args(r, feature=None, resize_max=None)
    add_fusion_args(r)
    r.set_defaults(func=_run)

    d = subparsers.add_parser("demo", help="render the tiny city, build the map, compare light / heavy / vanilla")
    d.add_argument("out", nargs="?", default="outputs/demo", help="output folder (default: outputs/demo)")
    d.add_argument("--scene", default="tiny", help="scene preset (default: tiny)")
    d.add_argument("--seed", type=int, default=0, help="scene seed (default: 0)")
    d.set_defaults(func=_demo)
