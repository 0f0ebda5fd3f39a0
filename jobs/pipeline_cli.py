"""`fuseloc global extract | localize | run | demo`: the end-to-end pipeline (`fuseloc codebook`
is jobs/codebook_cli.py).

    fuseloc run data/fountain/dataset.json --preset fuseloc-heavy --out runs/fountain
    fuseloc run data/fountain/dataset.json --preset vanilla --out runs/fountain    # reuses the caches
    fuseloc run --config runs/fountain/heavy-fuse-l0.5-random-0/config.json --out runs/again   # the same run
    fuseloc global extract data/fountain/dataset.json --preset vlad-aliked-64 --names db --out runs/fountain
    fuseloc localize data/fountain/dataset.json runs/fountain/codebook-....npz --variant heavy --out runs/fountain/heavy
    fuseloc demo [OUT]

Presets of `run` (`fuseloc run --list-presets`) map to (feature, global, fusion, localizer)
configurations in one table, `jobs.localize_set.PIPELINE_PRESETS`; the flags override parts.
`run --config` starts from the configuration a run recorded in its config.json instead (and
from its manifest, unless MANIFEST is given); the flags override parts of it the same way.
"""
from __future__ import annotations

import logging

from .cli_options import (
    add_feature_dir_arg,
    add_fusion_args,
    add_local_feature_args,
    add_localizer_args,
    add_manifest_arg,
    add_version_arg,
    feature_overrides,
    fusion_from_args,
    localizer_config,
    renamed,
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


DEFAULT_PIPELINE_PRESET = "fuseloc-heavy"


def read_run_config(path):
    """(manifest, PipelineConfig) from the config.json `run_pipeline` writes into a run folder
    (`{"manifest", "codebook", "model", "config"}`); FormatError when it is not one."""
    import json
    from pathlib import Path

    from ..core.configs import config_from_dict
    from ..core.errors import FormatError, FuseLocError
    from .localize_set import PipelineConfig

    path = Path(path)
    if path.is_dir():
        path = path / "config.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FormatError(path, None, "run configuration: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(path, None, f"run configuration: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise FormatError(path, None, "run configuration: expected the config.json `fuseloc run` writes "
                                      "(an object with a \"config\" object)")
    try:
        config = config_from_dict(PipelineConfig, data["config"])
    except FuseLocError as e:
        raise FormatError(path, None, f"run configuration: {e}") from None
    return data.get("manifest"), config


def run_config_from_args(args):
    """(manifest, PipelineConfig) the `run` flags describe: --config's recorded configuration or
    the --preset, then the flags that were given on top."""
    from dataclasses import replace

    from ..core.errors import ConfigError
    from .localize_set import pipeline_preset

    manifest = args.manifest
    if args.config is not None:
        if args.preset is not None:
            raise ConfigError("give --config or --preset, not both")
        recorded_manifest, config = read_run_config(args.config)
        manifest = manifest or recorded_manifest
    else:
        config = pipeline_preset(args.preset or DEFAULT_PIPELINE_PRESET)
    overrides = feature_overrides(args)
    if overrides:
        config = config.with_feature(**overrides)
    if args.vlad_clusters is not None and config.global_descriptor.name == "vlad":
        config = replace(config, global_descriptor=replace(config.global_descriptor, num_clusters=args.vlad_clusters))
    localizer = localizer_config(args, base=config.localizer)
    config = replace(config, fusion=fusion_from_args(config.fusion, args), localizer=localizer,
                     hloc=replace(config.hloc, pose=localizer.pose))
    return manifest, config


def _run(args) -> int:
    from .localize_set import PIPELINE_PRESETS, run_pipeline

    if args.list_presets:
        for name, c in PIPELINE_PRESETS.items():
            print(f"{name:<20} {c.method:<8} {c.label:<16} {c.feature.tag:<24} {c.fusion.tag}")
        return 0
    manifest, config = run_config_from_args(args)
    if manifest is None or args.out is None:
        from ..core.errors import ConfigError

        raise ConfigError("fuseloc run needs MANIFEST (or --config) and --out DIR")
    print(run_pipeline(manifest, config, args.out, triangulate=not args.no_triangulate, plots=not args.no_plots))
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
    add_manifest_arg(ge)
    ge.add_argument("--preset", default="vlad-aliked-64", metavar="NAME",
                    help="global descriptor preset: vlad-aliked-64, vlad-sift-64, gem-aliked, megaloc, ... "
                         "(default: vlad-aliked-64)")
    ge.add_argument("--names", default="db", choices=["db", "queries"],
                    help="which images: the database's or the queries (default: db)")
    ge.add_argument("--out", required=True, help="output folder")
    add_feature_dir_arg(ge, "VLAD's local features; default: OUT/features")
    ge.add_argument("--overwrite", action="store_true", help="recompute even if the output file exists")
    add_local_feature_args(ge, feature=None, resize_max=None, inherited="the VLAD preset's")
    ge.set_defaults(func=_global_extract)

    lo = subparsers.add_parser("localize", help="localize a dataset's queries against a codebook")
    add_manifest_arg(lo)
    lo.add_argument("codebook", metavar="CODEBOOK",
                    help="codebook: a .npz file, a store folder or a store URL (s3://...)")
    add_version_arg(lo)
    add_localizer_args(lo, variants=("light", "heavy", "hloc"))
    lo.add_argument("--num-retrieved", type=int, default=10, metavar="N",
                    help="database images retrieved per query (hloc baseline; default: 10)")
    lo.add_argument("--matcher", default="mnn",
                    help="2D-2D matcher (hloc baseline): mnn or lightglue (default: mnn)")
    add_feature_dir_arg(lo, "the queries'; default: the codebook's folder/features")
    lo.add_argument("--global-dir", default=None, metavar="DIR",
                    help="folder of the query global descriptors (global-TAG-queries.npz; default: the codebook's "
                         "folder)")
    lo.add_argument("--out", required=True, help="output folder (results-*.txt, records-*.parquet)")
    lo.set_defaults(func=_localize)

    r = subparsers.add_parser("run", help="the whole chain: map, globals, codebook, localize, evaluate",
                              description="Triangulates the map when its model has no points, extracts the "
                                          "database globals, builds the codebook, localizes the queries and "
                                          "scores them. Caches in --out are shared by every preset run there. "
                                          "Writes the configuration to <run folder>/config.json; --config reads "
                                          "it back.")
    add_manifest_arg(r, optional=True, detail="; default: the one --config recorded")
    r.add_argument("--preset", default=None, metavar="NAME",
                   help=f"pipeline preset (default: {DEFAULT_PIPELINE_PRESET}; --list-presets)")
    r.add_argument("--config", default=None, metavar="CONFIG_JSON",
                   help="run configuration file (the config.json a run wrote, or its folder), instead of --preset")
    r.add_argument("--out", default=None, help="output folder (caches + one subfolder per configuration)")
    r.add_argument("--list-presets", action="store_true", help="print the presets and exit")
    r.add_argument("--no-triangulate", action="store_true", help="fail instead of triangulating a model without points")
    r.add_argument("--no-plots", action="store_true", help="write summary.json only (no plots)")
    r.add_argument("--vlad-clusters", type=int, default=None, metavar="K",
                   help="VLAD vocabulary size (default: the preset's)")
    renamed(r, "--num-clusters", "--vlad-clusters")
    add_localizer_args(r, preset=None)
    add_local_feature_args(r, feature=None, resize_max=None)
    add_fusion_args(r)
    r.set_defaults(func=_run)

    d = subparsers.add_parser("demo", help="render the tiny city, build the map, compare light / heavy / vanilla")
    d.add_argument("out", nargs="?", default="outputs/demo", metavar="OUT", help="output folder (default: outputs/demo)")
    d.add_argument("--scene", default="tiny", metavar="NAME", help="scene preset: tiny, small or city (default: tiny)")
    d.add_argument("--seed", type=int, default=0, help="scene seed (layout, textures and noise; default: 0)")
    d.set_defaults(func=_demo)
