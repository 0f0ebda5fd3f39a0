"""`fuseloc run`: the whole chain on a dataset: map, global descriptors, codebook, localization, evaluation.

    fuseloc run data/fountain/dataset.json --preset fuseloc-heavy --out runs/fountain
    fuseloc run data/fountain/dataset.json --preset vanilla --out runs/fountain    # reuses the caches
    fuseloc run --config runs/fountain/heavy-fuse-l0.7-pcaw-gunit/config.json --out runs/again   # the same run

Presets (`fuseloc run --list-presets`) map to (feature, global, fusion, localizer)
configurations in one table, `jobs.localize_set.PIPELINE_PRESETS`; the flags override parts.
`run --config` starts from the configuration a run recorded in its config.json instead (and
from its manifest, unless MANIFEST is given); the flags override parts of it the same way.
"""
from __future__ import annotations

from .cli_options import (
    add_fusion_args,
    add_local_feature_args,
    add_localizer_args,
    add_manifest_arg,
    feature_overrides,
    fusion_from_args,
    localizer_config,
    renamed,
)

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


def _map_geometry(manifest, config, args) -> None:
    """The map geometry on Ray (jobs/map_geometry.py, `--actors` workers): where `run_pipeline`
    would triangulate (a model without points and no finished map in --out) a map large enough
    for Ray, the job builds the map into the same folder first, and `run_pipeline` reuses it. A
    local cluster started here is stopped again (the rest of the run does not use Ray)."""
    from pathlib import Path

    from ..pipeline.triangulation import MapPaths, run_name
    from ..storage.colmap import read_model
    from ..storage.manifest import load_manifest
    from .localize_set import FEATURES_DIR
    from .map_cli import geometry_config, ray_init_args
    from .map_geometry import triangulate_map_on_ray
    from .ray_runtime import stop_local_ray

    geometry = geometry_config(args)
    m = load_manifest(manifest).check().resolve()
    reference = read_model(m.model)
    if reference.num_points3D() > 0 or not geometry.actors_for(reference.num_images()) \
            or MapPaths(Path(args.out) / run_name(config.feature, config.matcher)).complete:
        return  # run_pipeline attaches, reuses or triangulates in this process
    import ray

    started = not ray.is_initialized()
    try:
        triangulate_map_on_ray(m.images, m.model, config.feature, config.matcher, args.out,
                               config=config.triangulation, feature_dir=Path(args.out) / FEATURES_DIR,
                               geometry=geometry, ray_init=ray_init_args(args))
    finally:
        if started:
            stop_local_ray()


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
    if not args.no_triangulate:
        _map_geometry(manifest, config, args)
    print(run_pipeline(manifest, config, args.out, triangulate=not args.no_triangulate, plots=not args.no_plots))
    return 0


def register(subparsers) -> None:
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
    from .map_cli import add_geometry_args

    add_geometry_args(r)
    r.set_defaults(func=_run)
