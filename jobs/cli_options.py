"""Command-line options that several `fuseloc` subcommands share, defined once so that one name
has one meaning and one help text everywhere (tests/test_cli.py checks the whole tree; the rules
are in jobs/cli.py's docstring):

    add_manifest_arg(parser)                        # MANIFEST
    add_local_feature_args(parser)                  # map triangulate / attach: the project default
    feature = local_feature_config(args)            # FeatureConfig (ConfigError on bad values)
    add_local_feature_args(parser, feature=None, resize_max=None)   # overrides of a preset only
    overrides = feature_overrides(args)             # {"name"?, "max_keypoints"?, "resize_max"?, "memory_budget_mb"?}
    add_feature_dir_arg(parser, "default: ...")     # --feature-dir
    add_version_arg(parser)                         # --version (a codebook store version)
    add_ray_args(parser)                            # --address [--num-cpus --ray-temp-dir]
    add_actors_arg(parser, "default: ...")          # --actors (a Ray job's worker pool)
    add_localizer_args(parser); localizer_config(args)
    add_fusion_args(parser); fusion_from_args(base, args)
    renamed(parser, "--old", "--new")               # the old name fails, naming the new one

Heavy imports stay inside the functions (the CLI imports every command module at start-up).
"""
from __future__ import annotations

import argparse

#: `add_local_feature_args`' default: the project's DEFAULT_FEATURE (pipeline/features/registry.py),
#: for commands with no preset or map to inherit the local features from.
PROJECT_DEFAULT = "project-default"


def _default_text(value) -> str:
    return "the preset's" if value is None else str(value)


def add_manifest_arg(p: argparse.ArgumentParser, optional: bool = False, detail: str = "") -> None:
    """The positional MANIFEST (a dataset.json or its folder)."""
    p.add_argument("manifest", metavar="MANIFEST", nargs="?" if optional else None,
                   help=f"dataset manifest (dataset.json, or its folder{detail})")


def add_local_feature_args(p: argparse.ArgumentParser, feature: str | None = PROJECT_DEFAULT,
                           max_keypoints: int | None = None, resize_max: int | None = PROJECT_DEFAULT,
                           inherited: str = "the preset's") -> None:
    """Add `--feature`, `--max-keypoints`, `--resize-max` with these defaults (PROJECT_DEFAULT:
    DEFAULT_FEATURE's; None: the flag only overrides what the command inherits, described by
    `inherited`, when given)."""
    if PROJECT_DEFAULT in (feature, resize_max):
        from ..pipeline.features.registry import DEFAULT_FEATURE

        feature = DEFAULT_FEATURE.name if feature == PROJECT_DEFAULT else feature
        resize_max = DEFAULT_FEATURE.resize_max if resize_max == PROJECT_DEFAULT else resize_max

    def text(value):
        return inherited if value is None else str(value)

    p.add_argument("--feature", default=feature, metavar="NAME",
                   help=f"local feature preset: sift, aliked-n16, disk, xfeat, ... (default: {text(feature)})")
    p.add_argument("--max-keypoints", type=int, default=max_keypoints, metavar="N",
                   help=f"keypoint budget per image (default: {text(max_keypoints)})")
    p.add_argument("--resize-max", type=int, default=resize_max, metavar="PX",
                   help=f"longest image side for detection (0: full size; default: {text(resize_max)})")
    from ..core.features import DEFAULT_MEMORY_BUDGET_MB

    p.add_argument("--memory-budget", type=int, default=None, metavar="MB",
                   help="peak resident memory of a feature extraction worker; batch sizes, tiles or a resolution "
                        f"cap follow from it (0: unbounded; default: {DEFAULT_MEMORY_BUDGET_MB})")


def add_feature_dir_arg(p: argparse.ArgumentParser, detail: str) -> None:
    """`--feature-dir`: a local features folder (FeatureStore), precomputed or shared."""
    p.add_argument("--feature-dir", default=None, metavar="DIR", help=f"local features folder (FeatureStore; {detail})")


def add_version_arg(p: argparse.ArgumentParser, detail: str = "default: the latest") -> None:
    """`--version`: a codebook store version (v000001, ...; a .npz codebook's only one is its name)."""
    p.add_argument("--version", default=None, metavar="VERSION", help=f"codebook store version ({detail})")


def add_ray_args(p: argparse.ArgumentParser, local_cluster: bool = True, modules: tuple[str, ...] = ("ray",)) -> None:
    """`--address` (and, for jobs that may start a local cluster, `--num-cpus`, `--ray-temp-dir`).
    Marks the command as a Ray command: `fuseloc` imports `modules` before logging is set up, so
    Ray's own console handlers are routed through FuseLoc's."""
    p.add_argument("--address", default=None,
                   help="Ray cluster to join (default: $RAY_ADDRESS, else a local cluster on this machine)")
    if local_cluster:
        p.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local Ray cluster (default: all)")
        p.add_argument("--ray-temp-dir", default=None, metavar="DIR",
                       help="temp folder of a local Ray cluster (default: Ray's)")
    p.set_defaults(third_party=modules)


def add_actors_arg(p: argparse.ArgumentParser, detail: str) -> None:
    """`--actors N`: the size of a Ray job's worker (actor) pool."""
    p.add_argument("--actors", type=int, default=None, metavar="N", help=f"maximum actor-pool size ({detail})")


class _Renamed(argparse.Action):
    def __init__(self, option_strings, dest, message: str, **kwargs):
        super().__init__(option_strings, dest=argparse.SUPPRESS, nargs="?", default=argparse.SUPPRESS,
                         help=argparse.SUPPRESS)
        self.message = message

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(self.message)


def renamed(p: argparse.ArgumentParser, old: str, new: str, why: str = "", message: str | None = None) -> None:
    """A removed option name: using it fails at once (exit 2) with the name that replaced it; it
    is not in --help and never accepted."""
    p.add_argument(old, action=_Renamed, message=message or f"{old} was renamed {new}{why}")


def feature_overrides(args: argparse.Namespace) -> dict:
    """The FeatureConfig fields the flags set (flags left at None are omitted); ConfigError or
    UnknownNameError on a bad value. `--resize-max 0` means full size (resize_max=None)."""
    from ..core.errors import ConfigError
    from ..pipeline.features.registry import feature_spec

    out = {}
    if args.feature is not None:
        feature_spec(args.feature)  # unknown names fail here, with the known ones listed
        out["name"] = args.feature
    if args.max_keypoints is not None:
        if args.max_keypoints < 1:
            raise ConfigError(f"--max-keypoints must be >= 1, got {args.max_keypoints}")
        out["max_keypoints"] = args.max_keypoints
    if args.resize_max is not None:
        if args.resize_max < 0:
            raise ConfigError(f"--resize-max must be >= 0, got {args.resize_max}")
        out["resize_max"] = args.resize_max or None
    if getattr(args, "memory_budget", None) is not None:
        if args.memory_budget < 0:
            raise ConfigError(f"--memory-budget must be >= 0, got {args.memory_budget}")
        out["memory_budget_mb"] = args.memory_budget or None
    return out


def local_feature_config(args: argparse.Namespace):
    """The FeatureConfig the flags describe: the `--feature` preset, then the other flags."""
    from ..core.errors import ConfigError
    from ..pipeline.features.registry import default_config

    overrides = feature_overrides(args)
    if "name" not in overrides:
        raise ConfigError("--feature is required")
    return default_config(overrides.pop("name"), **overrides)


# ----------------------------------------------------------------------------- the localizer


def add_localizer_args(p: argparse.ArgumentParser, preset: str | None = "light", variants=("light", "heavy")) -> None:
    """The LocalizerConfig flags: `--localizer PRESET` (pipeline.localize.LOCALIZER_PRESETS) and
    overrides of its parts. `preset` None: the flags override the command's own default (a
    pipeline or serve preset's localizer)."""
    p.add_argument("--localizer", default=preset, metavar="NAME",
                   help="localizer preset: light, heavy, light-covis, light-fast, light-city, ... "
                        f"(default: {_default_text(preset)})")
    p.add_argument("--variant", default=None, choices=variants,
                   help="localization variant (light: the query's own global descriptor is fused in; heavy: its "
                        "nearest database image's" + ("; hloc: the hierarchical baseline" if "hloc" in variants else "")
                        + "; default: the localizer preset's)")
    p.add_argument("--ratio", type=float, default=None,
                   help="Lowe ratio test (2D-3D matches against the codebook; 0: off; default: the preset's, off)")
    p.add_argument("--covisibility", type=int, default=None, metavar="N",
                   help="covisibility vote (keep only matches whose point one of the N database images with the "
                        "most match votes observes, before RANSAC; 0: off; default: the preset's)")
    p.add_argument("--index", default=None, metavar="NAME",
                   help="FAISS index preset: auto, exact, ivf, ivf-fp16, hnsw, ivf-pq (default: the preset's; "
                        "auto: exact up to 10k points, IVF with fp16 codes above)")
    p.add_argument("--nprobe", type=int, default=None, help="IVF cells visited per descriptor (default: the preset's)")
    p.add_argument("--nlist", type=int, default=None, help="IVF cells (default: 4 sqrt(points))")
    p.add_argument("--pose-threshold", type=float, default=None, metavar="PX",
                   help="RANSAC inlier threshold (original px; default: the preset's, 8)")
    p.add_argument("--verification-threshold", type=float, default=None, metavar="S",
                   help="least verification score of a returned pose ([0, 1]; 0: every pose returned, scored; "
                        "default: the preset's operating point, docs/verification.md)")
    p.add_argument("--candidates", type=int, default=None, metavar="K",
                   help="database images heavy fuses the query with, nearest first (one matching and PnP per "
                        "candidate, the best verified pose wins; default: the preset's, 1 as in the paper)")


def add_hloc_args(p: argparse.ArgumentParser) -> None:
    """The hierarchical baseline's flags (`--variant hloc`), after `add_localizer_args`."""
    p.add_argument("--num-retrieved", type=int, default=None, metavar="N",
                   help="database images retrieved per query (hloc baseline; default: 10)")
    p.add_argument("--matcher", default=None,
                   help="2D-2D matcher (hloc baseline): mnn or lightglue (default: mnn)")


def method_configs(args: argparse.Namespace):
    """(method, LocalizerConfig, HierarchicalConfig, MatcherConfig) of the localizer and hloc
    flags: `--variant hloc` is the hierarchical baseline, with the localizer's RANSAC and
    verification so both are compared at one operating point."""
    from dataclasses import replace

    from ..pipeline.hloc_baseline import HierarchicalConfig
    from ..pipeline.matchers import MatcherConfig

    localizer = localizer_config(args)
    method = "hloc" if args.variant == "hloc" else "fuseloc"
    hloc = HierarchicalConfig(pose=localizer.pose, verification=localizer.verification,
                              **({} if args.num_retrieved is None else {"num_retrieved": args.num_retrieved}))
    if method == "hloc":
        localizer = replace(localizer, variant="light")
    return method, localizer, hloc, MatcherConfig(args.matcher or MatcherConfig().name)


def localizer_config(args: argparse.Namespace, base=None):
    """The LocalizerConfig the flags describe: `--localizer` (or `base` when the flag is None),
    then each given flag on top. Unknown names raise UnknownNameError, bad values ConfigError."""
    from dataclasses import replace

    from ..core.errors import ConfigError, UnknownNameError
    from ..pipeline.covisibility import CovisibilityFilterConfig
    from ..pipeline.index import INDEX_PRESETS
    from ..pipeline.localize import localizer_preset

    config = localizer_preset(args.localizer) if args.localizer is not None or base is None else base
    changes = {}
    if args.variant is not None and args.variant in ("light", "heavy"):
        changes["variant"] = args.variant
    if args.ratio is not None:
        changes["ratio"] = args.ratio or None  # 0: off, as for every --ratio
    if args.covisibility is not None:
        if args.covisibility < 0:
            raise ConfigError(f"--covisibility must be >= 0, got {args.covisibility}")
        changes["covisibility"] = CovisibilityFilterConfig(top_images=args.covisibility) if args.covisibility else None
    index = config.index
    if args.index is not None:
        if args.index not in INDEX_PRESETS:
            raise UnknownNameError("index preset", args.index, INDEX_PRESETS)
        index = INDEX_PRESETS[args.index]
    index_changes = {k: getattr(args, k) for k in ("nprobe", "nlist") if getattr(args, k) is not None}
    if args.index is not None or index_changes:
        changes["index"] = replace(index, **index_changes)
    if args.pose_threshold is not None:
        if not args.pose_threshold > 0:
            raise ConfigError(f"--pose-threshold must be > 0 px, got {args.pose_threshold}")
        changes["pose"] = replace(config.pose, max_reproj_error=args.pose_threshold)
    if args.candidates is not None:
        changes["candidates"] = args.candidates  # LocalizerConfig refuses k < 1
    if args.verification_threshold is not None:
        from ..pipeline.verification import DEFAULT_VERIFICATION

        changes["verification"] = replace(config.verification or DEFAULT_VERIFICATION,
                                          threshold=args.verification_threshold)
    return replace(config, **changes)


def map_feature_config(args: argparse.Namespace, model):
    """(FeatureConfig, FeatureStore folder or None) for a stage that consumes the map `model`:
    the map's own record (map.json beside it, written by `map triangulate` / `map attach`), then
    the flags given on top; the project default when the model has no map.json. The store is
    the map's only while the flags leave its feature as recorded."""
    from dataclasses import replace

    from ..pipeline.features.registry import DEFAULT_FEATURE
    from ..storage.map_info import read_map_info

    info = read_map_info(model)
    base = info.feature if info is not None else DEFAULT_FEATURE
    feature = replace(base, **feature_overrides(args))
    store = info.features if info is not None and feature == info.feature else None
    return feature, store


# ----------------------------------------------------------------------------- fusion


def add_fusion_args(p: argparse.ArgumentParser, preset: str | None = None) -> None:
    """`--lambda`, `--truncation`, `--normalize`, `--global-scale`: overrides of a fusion preset;
    with `preset`, also `--fusion NAME` (the preset they override, default `preset`)."""
    if preset is not None:
        p.add_argument("--fusion", default=preset, metavar="NAME",
                       help=f"fusion preset: default (PCA-whitened unit-norm global, lambda 0.7), paper, vanilla, ... (default: {preset})")
    p.add_argument("--lambda", dest="lambda_", type=float, default=None,
                   help="weight of the local descriptor in the fused one ([0, 1]; 1: local only; default: the fusion "
                        "preset's)")
    p.add_argument("--truncation", default=None,
                   help="truncation of the global descriptor: random-K, first, center, last, gaussian-K, pca "
                        "(default: the fusion preset's)")
    p.add_argument("--normalize", default=None,
                   help="L2 normalisation of the fused descriptor: none, before, after, both (default: the fusion "
                        "preset's)")
    p.add_argument("--global-scale", default=None,
                   help="scale of the truncated global descriptor: none (the paper's) or unit (default: the fusion "
                        "preset's)")


def fusion_from_args(base, args):
    """`base` (a FusionConfig) with the fusion flags that were given."""
    from .localize_set import fusion_config

    return fusion_config(base, args.lambda_, args.truncation, args.normalize, args.global_scale)


def add_benchmark_arg(p: argparse.ArgumentParser) -> None:
    """The BENCHMARK positional of `dataset check|prepare` and `submission write`."""
    from ..storage.datasets import DATASET_NAMES

    p.add_argument("benchmark", choices=DATASET_NAMES, metavar="BENCHMARK",
                   help=f"benchmark dataset: {', '.join(DATASET_NAMES)}")
