"""Single-process stage functions of the end-to-end pipeline (hloc style: paths in, path out).

    feature_root = extract_local(manifest, feature_config, out / "features", names="db")
    db_globals   = extract_global(manifest, global_config, out, names="db", feature_dir=out / "features")
    codebook     = build_codebook_stage(model, feature_config, out / "features", db_globals, fusion, out)
    results      = localize_queries(manifest, codebook, LocalizerConfig("heavy"), out / "heavy")
    summary      = run_pipeline(manifest, "fuseloc-heavy", out)          # all of the above + evaluation

Output names record provenance: `global-vlad64-sift-k1024-r1024-db.npz`,
`codebook-sift-k1024-r1024+vlad64-sift-k1024-r1024+fuse-l0.7-pcaw-gunit.npz`,
`results-heavy.txt` beside `records-heavy.parquet`. Every stage reuses an output that already
exists (delete it, or pass `overwrite=True`, to recompute), so sweeping fusion configurations
costs a codebook build and a localization each: features and global descriptors are computed once.

The codebook records where its local features came from (`meta["local_features"]`: the
FeatureConfig, the feature store and the COLMAP model whose points2D index it) and its global
descriptor (`meta["global_descriptor"]`: the GlobalConfig), so `localize_queries` extracts the
query side with exactly the database's extractors from the codebook alone.

Configurations are the project's typed dataclasses; `PIPELINE_PRESETS` names complete ones
(feature, global, fusion, localizer) for the CLI (`fuseloc run --preset NAME`) and the demo.
"""
from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from ..core.codebook import CodebookError
from ..core.configs import config_to_dict
from ..core.errors import ConfigError, FuseLocError, UnknownNameError
from ..core.features import FeatureConfig
from ..pipeline.features.registry import DEFAULT_FEATURE
from ..pipeline.fusion import DEFAULT_FUSION, FUSION_PRESETS, FusionConfig, TruncationConfig
from ..pipeline.global_features.base import GlobalConfig
from ..pipeline.global_features.registry import vlad_for
from ..pipeline.hloc_baseline import HierarchicalConfig
from ..pipeline.index import IndexConfig
from ..pipeline.localize import (
    LOCALIZER_POSE,
    LOCALIZER_PRESETS,
    LocalizerConfig,
    localizer_preset,
)
from ..pipeline.matchers import MatcherConfig
from ..pipeline.triangulation import MAP_TRIANGULATION, TriangulationConfig

logger = logging.getLogger(__name__)

METHODS = ("fuseloc", "hloc")
IMAGE_SETS = ("db", "queries")
FEATURES_DIR = "features"


# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class PipelineConfig:
    """Everything one end-to-end run needs. `method` "fuseloc" localizes with `localizer`
    (light/heavy; vanilla is fusion lambda = 1), "hloc" with `hloc` (top-k retrieval + 2D-2D
    `matcher` + PnP; it still builds the codebook file for the database global descriptors).
    `matcher` also builds the map's tracks when the model has no points (`triangulation`)."""

    feature: FeatureConfig = field(default_factory=lambda: DEFAULT_FEATURE)
    global_descriptor: GlobalConfig = field(default_factory=lambda: vlad_for(DEFAULT_FEATURE))
    fusion: FusionConfig = field(default_factory=lambda: DEFAULT_FUSION)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    method: str = "fuseloc"
    hloc: HierarchicalConfig = field(default_factory=HierarchicalConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    triangulation: TriangulationConfig = field(default_factory=lambda: MAP_TRIANGULATION)

    def __post_init__(self):
        if self.method not in METHODS:
            raise UnknownNameError("localization method", self.method, METHODS)

    @property
    def label(self) -> str:
        return localization_label(self.method, self.localizer, self.hloc, self.matcher)

    def with_feature(self, **changes) -> "PipelineConfig":
        """The same run with other local features; the VLAD global descriptor follows them
        (it aggregates the very same local descriptors, so they are extracted once)."""
        feature = replace(self.feature, **changes)
        g = self.global_descriptor
        if g.name == "vlad":
            g = vlad_for(feature, g.num_clusters)
        return replace(self, feature=feature, global_descriptor=g)


def localization_label(method: str, localizer: LocalizerConfig, hloc: HierarchicalConfig,
                       matcher: MatcherConfig) -> str:
    """Short name of a localization for output files: `light`, `heavy-ratio0.9`, `heavy-covis10`,
    `light-covis3-nprobe4`, `light-flat`, `heavy-k3`, `heavy-k3merged`, `hloc-top10-mnn`."""
    if method == "hloc":
        return f"hloc-top{hloc.num_retrieved}-{matcher.name}"
    candidates = ""
    if localizer.variant == "heavy" and localizer.candidates > 1:
        mode = localizer.candidate_mode
        candidates = f"-k{localizer.candidates}" + ("" if mode == LocalizerConfig().candidate_mode else mode)
    return (localizer.variant + candidates + (f"-ratio{localizer.ratio:g}" if localizer.ratio is not None else "")
            + (f"-covis{localizer.covisibility.top_images}" if localizer.covisibility is not None else "")
            + index_label(localizer.index))


def index_label(index: IndexConfig) -> str:
    """The index settings that change results, as a label suffix ("" for the defaults): kind
    unless `auto`, nlist when set, nprobe when not the default."""
    default = IndexConfig()
    parts = ([index.kind] if index.kind != default.kind else []) \
        + ([f"nlist{index.nlist}"] if index.nlist is not None else []) \
        + ([f"nprobe{index.nprobe}"] if index.nprobe != default.nprobe else [])
    return "".join(f"-{p}" for p in parts)


def _preset(localizer: str, fusion: FusionConfig, method: str = "fuseloc") -> PipelineConfig:
    return PipelineConfig(fusion=fusion, localizer=localizer_preset(localizer), method=method,
                          hloc=HierarchicalConfig(pose=LOCALIZER_POSE))


#: Named end-to-end configurations: (feature, global, fusion, localizer) in one table. Every
#: localizer preset NAME (`pipeline.localize.LOCALIZER_PRESETS`) gives `fuseloc-NAME` with the
#: default fusion (`pipeline.fusion.DEFAULT_FUSION`: PCA-whitened unit-norm global at lambda 0.7, the best
#: measured); `fuseloc-*-paper` keep the paper's literal formula (lambda 0.5, no rescaling),
#: whose global part weighs only ~sqrt(D/G) here (docs/ablation.md).
PIPELINE_PRESETS: dict[str, PipelineConfig] = {
    **{f"fuseloc-{name}": _preset(name, DEFAULT_FUSION) for name in LOCALIZER_PRESETS},
    "fuseloc-light-paper": _preset("light", FUSION_PRESETS["paper"]),
    "fuseloc-heavy-paper": _preset("heavy", FUSION_PRESETS["paper"]),
    "vanilla": _preset("light", FusionConfig(lambda_=1.0)),
    "hloc": _preset("light", FusionConfig(lambda_=1.0), method="hloc"),
}


def pipeline_preset(name: str) -> PipelineConfig:
    if name not in PIPELINE_PRESETS:
        raise UnknownNameError("pipeline preset", name, PIPELINE_PRESETS)
    return PIPELINE_PRESETS[name]


def global_tag(config: GlobalConfig) -> str:
    """Provenance string of a global descriptor: `vlad64-aliked-n16-k1024-r1024`, `gem-aliked-n16-block4-p3`."""
    c = config
    if c.name == "vlad":
        return f"vlad{c.num_clusters}-" + FeatureConfig(c.local, c.local_max_keypoints, c.resize_max).tag
    size = f"-{c.resize[0]}x{c.resize[1]}" if c.resize else (f"-r{c.resize_max}" if c.resize_max else "-rfull")
    if c.name == "gem":
        tag = f"gem-{c.backbone}-{c.layer}-p{c.gem_p:g}"
        tag += (f"-pyr{c.pyramid}" if c.pyramid else "") + (f"-pca{c.pca_dim}" if c.pca_dim else "")
        return tag + size
    if c.name == "hub":
        return f"hub-{Path(str(c.hub_repo)).name}-{c.hub_entry}" + size
    if c.name == "place":  # trained on the database poses with `seed`
        return (f"place{c.num_clusters}-{c.backbone}-{c.layer}-pool{c.trunk_pool}" + (f"-pca{c.pca_dim}" if c.pca_dim else "")
                + f"-s{c.seed}" + size)
    return f"{c.name}-{c.backbone}-{c.num_clusters}-{Path(str(c.weights)).stem}" + size


# ----------------------------------------------------------------------------- inputs


def _manifest(manifest):
    from ..storage.manifest import DatasetManifest, load_manifest

    m = manifest if isinstance(manifest, DatasetManifest) else load_manifest(manifest)
    return m.check().resolve()


def image_names(manifest, names: str | Sequence[str]) -> list[str]:
    """"db": the map model's image names (sorted); "queries": the query list's; or a list."""
    if not isinstance(names, str):
        return list(names)
    if names not in IMAGE_SETS:
        raise UnknownNameError("image set", names, IMAGE_SETS)
    m = _manifest(manifest)
    if names == "db":
        from ..storage.colmap import read_model

        return sorted(im.name for im in read_model(m.model).images.values())
    if m.queries is None:
        raise FuseLocError(f"dataset {m.name} ({m.source}) has no query list")
    from ..storage.queries import read_query_list

    return [q.name for q in read_query_list(m.queries)]


# ----------------------------------------------------------------------------- stages


def extract_local(manifest, feature_config: FeatureConfig, feature_dir: str | Path,
                  names: str | Sequence[str] = "db") -> Path:
    """Local features of the database ("db") or query ("queries") images into the store
    `feature_dir / feature_config.tag` (resumable); returns the store folder."""
    from ..pipeline.features.extract import extract_features

    m = _manifest(manifest)
    return extract_features(m.images, image_names(m, names), feature_config, feature_dir)


def global_path(out_dir: str | Path, config: GlobalConfig, names: str) -> Path:
    return Path(out_dir) / f"global-{global_tag(config)}-{names}.npz"


def extract_global(manifest, global_config: GlobalConfig, out_dir: str | Path, names: str = "db",
                   feature_dir: str | Path | None = None, state: dict | None = None,
                   overwrite: bool = False) -> Path:
    """Global descriptors of the database or query images -> `out_dir/global-{tag}-{names}.npz`.

    For "db", a method that is fitted on the database (VLAD vocabulary, PCA) is fitted here on
    the database images and its state is stored in the file. For "queries" the fitted state is
    `state` (e.g. a codebook's `global_state`), else read from the database file in `out_dir`
    (computed first when missing). VLAD aggregates the local features of its `local` config,
    extracted into (or read from) `feature_dir` (default `out_dir/features`).
    """
    from ..pipeline.global_features.registry import get_global_extractor
    from ..storage.codebook_file import (
        read_global_descriptors,
        write_global_descriptors,
    )
    from ..storage.feature_store import FeatureStore
    from ..storage.images import read_image

    if names not in IMAGE_SETS:
        raise UnknownNameError("image set", names, IMAGE_SETS)
    path = global_path(out_dir, global_config, names)
    if path.is_file() and not overwrite:
        logger.info("global descriptors: reusing %s", path)
        return path
    m = _manifest(manifest)
    todo = image_names(m, names)
    feature_dir = Path(feature_dir) if feature_dir is not None else Path(out_dir) / FEATURES_DIR
    extractor = get_global_extractor(global_config)
    local_store = None
    if global_config.name == "vlad":
        local_store = FeatureStore(extract_local(m, extractor.local_config, feature_dir, todo))

    def local_of(name):
        return None if local_store is None else local_store.get(name)

    if names == "db" and getattr(extractor, "needs_poses", False):  # trained on the database poses
        from ..pipeline.global_features.place_training import DatabaseViews
        from ..storage.colmap import read_model

        views = DatabaseViews.from_reconstruction(read_model(m.model), todo)
        extractor.fit(images=(read_image(m.images / n) for n in todo), views=views)
    elif names == "db" and extractor.needs_fit:
        if local_store is not None:  # the vocabulary needs the descriptors only, not the pixels
            extractor.fit(local=[local_store.get(n) for n in todo])
        else:
            extractor.fit(images=(read_image(m.images / n) for n in todo))
    elif extractor.needs_fit:
        if state is None:
            state = read_global_descriptors(extract_global(m, global_config, out_dir, "db", feature_dir)).state
        extractor.load_state(state)
    descs = []
    for name in tqdm(todo, desc=f"global {global_tag(global_config)} ({names})", unit="img", disable=len(todo) < 2):
        local = local_of(name)
        # VLAD needs no pixels when the local features are there
        image = None if local is not None else read_image(m.images / name)
        descs.append(extractor.extract(image, local))
    meta = {"name": global_config.name, "tag": global_tag(global_config), "config": config_to_dict(global_config),
            "images": names}
    path = write_global_descriptors(path, todo, np.stack(descs), meta=meta, state=extractor.state())
    logger.info("global descriptors: %d x %d -> %s", len(todo), extractor.dim, path)
    return path


def codebook_path(out_dir: str | Path, feature_config: FeatureConfig, global_descriptor_tag: str,
                  fusion_config: FusionConfig) -> Path:
    return Path(out_dir) / f"codebook-{feature_config.tag}+{global_descriptor_tag}+{fusion_config.tag}.npz"


def build_codebook_stage(model_path: str | Path, feature_config: FeatureConfig, feature_dir: str | Path,
                         global_descriptors: str | Path, fusion_config: FusionConfig, out_dir: str | Path,
                         overwrite: bool = False) -> Path:
    """COLMAP model + its local features (`feature_dir / feature_config.tag`, the store whose
    keypoints the model's points2D are) + database global descriptors -> the fused codebook
    `out_dir/codebook-{feature}+{global}+{fusion}.npz` (`pipeline.codebook.build_codebook`).
    Raises CodebookError for a model without 3D points."""
    from ..pipeline.codebook import build_codebook
    from ..pipeline.features.extract import feature_store_path
    from ..storage.codebook_file import read_global_descriptors
    from ..storage.colmap import read_model

    gmeta = read_global_descriptors(global_descriptors).meta
    path = codebook_path(out_dir, feature_config, gmeta.get("tag", Path(global_descriptors).stem), fusion_config)
    if path.is_file() and not overwrite:
        logger.info("codebook: reusing %s", path)
        return path
    if read_model(model_path).num_points3D() == 0:
        raise CodebookError(f"map model {model_path} has no 3D points: triangulate it first "
                            "(`fuseloc map triangulate`, or `fuseloc run` with triangulation on)")
    store = feature_store_path(feature_dir, feature_config)
    t = time.perf_counter()
    out = build_codebook(model_path, store, global_descriptors, fusion_config, path, feature=feature_config)
    logger.info("codebook %s built in %.1f s", out.name, time.perf_counter() - t)
    return out


def _check_hloc_inputs(model_path, feature_store) -> None:
    if not model_path or not feature_store:
        raise ConfigError("hloc needs the map model and the database features the codebook was built from, and "
                          "this codebook does not record them: build it with `fuseloc codebook build` or "
                          "`fuseloc run`, which record both")


def check_hloc_codebook(codebook) -> None:
    """ConfigError unless `codebook` records the map model and database features hloc needs (a
    cheap check for a driver, before workers load them)."""
    local_meta = codebook.meta.get("local_features", {})
    _check_hloc_inputs(local_meta.get("model"), local_meta.get("store"))


def _localizer(codebook, method: str, localizer_config, hloc_config, matcher_config, model_path, feature_store):
    """The localizer object of `method` over a loaded codebook."""
    if method == "fuseloc":
        from ..pipeline.localize import Localizer

        return Localizer(codebook, localizer_config)
    _check_hloc_inputs(model_path, feature_store)
    from ..pipeline.hloc_baseline import HierarchicalLocalizer
    from ..pipeline.matchers import get_matcher
    from ..storage.colmap import read_model
    from ..storage.feature_store import FeatureStore

    return HierarchicalLocalizer(read_model(model_path), FeatureStore(feature_store), codebook.db_global,
                                 codebook.db_image_names, matcher=get_matcher(matcher_config), config=hloc_config)


def make_localizer(codebook, method: str = "fuseloc", localizer_config: LocalizerConfig | None = None,
                   hloc_config: HierarchicalConfig | None = None, matcher_config: MatcherConfig | None = None):
    """The localizer of `method` over a loaded codebook, with the map model and database features
    the codebook records (hloc needs both; `fuseloc` the codebook alone)."""
    if method not in METHODS:
        raise UnknownNameError("localization method", method, METHODS)
    local_meta = codebook.meta.get("local_features", {})
    return _localizer(codebook, method, localizer_config or LocalizerConfig(), hloc_config or HierarchicalConfig(),
                      matcher_config or MatcherConfig(), local_meta.get("model"), local_meta.get("store"))


def _state_digest(state: dict) -> str:
    """Short content hash of a fitted global state (which vocabulary a cached descriptor used)."""
    h = hashlib.sha1()
    for k in sorted(state):
        h.update(k.encode())
        h.update(np.ascontiguousarray(state[k]).tobytes())
    return h.hexdigest()[:12]


def encode_queries(encoder, images_root: str | Path, names: Sequence[str], feature_dir: str | Path,
                   global_dir: str | Path) -> tuple[dict, dict]:
    """({name: LocalFeatures}, {name: global `[G]`}) of query images through `encoder` (the map's
    QueryEncoder), cached: local features in the store `feature_dir / feature.tag`, global
    descriptors in `global_dir/global-{tag}-queries.npz` (recomputed when the fitted state it
    was made with is not the encoder's). What a cache returns is bit-identical to a fresh run:
    the store keeps float32."""
    from ..storage.codebook_file import (
        read_global_descriptors,
        write_global_descriptors,
    )
    from ..storage.feature_store import FeatureStore
    from ..storage.images import read_image

    store = FeatureStore(Path(feature_dir) / encoder.feature.tag)
    gpath = global_path(global_dir, encoder.global_config, "queries")
    digest = _state_digest(encoder.global_state)
    cached = {}
    if gpath.is_file():
        g = read_global_descriptors(gpath)
        if g.meta.get("state_digest") == digest:
            cached = g.as_dict()
    names = list(names)
    todo = [n for n in names if n not in store or n not in cached]
    for name in tqdm(todo, desc=f"query features ({encoder.feature.tag})", unit="img", disable=len(todo) < 2):
        # the pixels only where something still needs them (a VLAD over stored features does not)
        needs_pixels = name not in store or encoder.needs_image_for_global()
        image = read_image(Path(images_root) / name) if needs_pixels else None
        if name not in store:
            store.put(name, encoder.local(image))
        local = store.get(name)  # the float32 round trip every later reader sees
        if name not in cached:
            cached[name] = encoder.global_(image, local)
    if todo:
        meta = {"name": encoder.global_config.name, "tag": global_tag(encoder.global_config),
                "config": config_to_dict(encoder.global_config), "images": "queries", "state_digest": digest}
        keep = sorted(cached)
        write_global_descriptors(gpath, keep, np.stack([cached[n] for n in keep]), meta=meta)
    return {n: store.get(n) for n in names}, {n: cached[n] for n in names}


def localize_queries(manifest, codebook: str | Path, localizer_config: LocalizerConfig | None,
                     out_dir: str | Path, method: str = "fuseloc", *, version: str | None = None,
                     feature_dir: str | Path | None = None, global_dir: str | Path | None = None,
                     hloc_config: HierarchicalConfig | None = None, matcher_config: MatcherConfig | None = None,
                     label: str | None = None) -> Path:
    """Localize the manifest's queries against a codebook (a `.npz`, a store folder or URL, at
    `version`); returns the results file `out_dir/results-{label}.txt` (benchmark format:
    `name qw qx qy qz tx ty tz`, unlocalized queries left out) and writes
    `out_dir/records-{label}.parquet` (`storage.records`) beside it.

    Queries are encoded by the codebook's own QueryEncoder, cached (`encode_queries`): local
    features in `feature_dir` (default: `features/` beside a `.npz`, `out_dir/features` for a
    store), global descriptors in `global_dir` (default: the same folder's parent).
    method "hloc" uses the codebook's database global descriptors and the model and feature
    store it records (`hloc_config`, `matcher_config`). Per-query timings exclude extraction:
    `timings["localize"]` is the wall time of matching + pose alone.
    """
    from ..pipeline.query_encoder import QueryEncoder
    from ..storage.codebooks import is_store, open_codebook
    from ..storage.poses import write_poses
    from ..storage.queries import read_query_list
    from ..storage.records import write_records

    if method not in METHODS:
        raise UnknownNameError("localization method", method, METHODS)
    localizer_config = localizer_config or LocalizerConfig()
    hloc_config = hloc_config or HierarchicalConfig()
    matcher_config = matcher_config or MatcherConfig()
    m = _manifest(manifest)
    if m.queries is None:
        raise FuseLocError(f"dataset {m.name} ({m.source}) has no query list")
    _, book = open_codebook(codebook, version)
    encoder = QueryEncoder.from_codebook(book)
    cache_root = Path(out_dir) if is_store(codebook) else Path(codebook).parent
    feature_dir = Path(feature_dir) if feature_dir is not None else cache_root / FEATURES_DIR
    global_dir = Path(global_dir) if global_dir is not None else cache_root

    queries = read_query_list(m.queries)
    qlocal, qglobal = encode_queries(encoder, m.images, [q.name for q in queries], feature_dir, global_dir)
    localizer = make_localizer(book, method, localizer_config, hloc_config, matcher_config)
    label = label or localization_label(method, localizer_config, hloc_config, matcher_config)
    results = []
    for q in tqdm(queries, desc=f"localize ({label})", unit="query", disable=len(queries) < 2):
        t = time.perf_counter()
        r = localizer.localize_features(qlocal[q.name], qglobal[q.name], q.camera, q.name)
        r.timings["localize"] = time.perf_counter() - t
        results.append(r)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results_path = write_poses({r.name: r.cam_from_world for r in results}, out_dir / f"results-{label}.txt")
    write_records(results, records_path(results_path))
    seconds = sum(r.timings["localize"] for r in results)
    logger.info("%s: %d/%d queries localized, %.2f queries/s (extraction excluded) -> %s", label,
                sum(r.localized for r in results), len(results), len(results) / max(seconds, 1e-9), results_path)
    return results_path


def records_path(results_path: str | Path) -> Path:
    """`results-X.txt` -> `records-X.parquet` beside it."""
    p = Path(results_path)
    return p.with_name("records-" + p.stem.removeprefix("results-") + ".parquet")


# ----------------------------------------------------------------------------- the whole chain


def map_model(manifest, config: PipelineConfig, out_dir: str | Path, triangulate: bool = True) -> Path:
    """The map's COLMAP model with points2D = the stored keypoints of `config.feature`:

    - a model with 3D points whose map.json records exactly `config.feature`: itself;
    - any other model with 3D points (an SfM model of your own, another feature's map): our
      features attached to its observations (`pipeline.sfm_attach`) into
      `out_dir/attach-{feature}-r5/model` (reused when present);
    - a model of known poses without points: triangulated into
      `out_dir/map-{feature}-{matcher}/model` (reused when present); with `triangulate=False`
      that is an error (CodebookError)."""
    from ..pipeline.sfm_attach import attach_features_to_model
    from ..pipeline.triangulation import MapPaths, run_name, triangulate_map
    from ..storage.colmap import read_model
    from ..storage.map_info import read_map_info

    m = _manifest(manifest)
    if read_model(m.model).num_points3D() > 0:
        info = read_map_info(m.model)
        if info is not None and info.feature == config.feature:
            return m.model
        attached = Path(out_dir) / f"attach-{config.feature.tag}-r5"
        recorded = read_map_info(attached / "model")
        if recorded is not None and recorded.feature == config.feature and (attached / "model").is_dir():
            logger.info("map: reusing %s", attached / "model")
            return attached / "model"
        logger.info("map: the model's points2D are not %s keypoints: attaching them to its observations",
                    config.feature.tag)
        return attach_features_to_model(m.images, m.model, config.feature, out_dir,
                                        feature_dir=Path(out_dir) / FEATURES_DIR)
    if not triangulate:
        raise CodebookError(f"the map model {m.model} has no 3D points and triangulation is disabled: "
                            "nothing to build a codebook from")
    paths = MapPaths(Path(out_dir) / run_name(config.feature, config.matcher))
    if paths.info.is_file() and (paths.model / "points3D.bin").is_file():
        logger.info("map: reusing %s", paths.model)
        return paths.model
    return triangulate_map(m.images, m.model, config.feature, config.matcher, out_dir,
                           config=config.triangulation, feature_dir=Path(out_dir) / FEATURES_DIR)


def run_pipeline(manifest, config: PipelineConfig | str, out_dir: str | Path, triangulate: bool = True,
                 run_dir: str | Path | None = None, plots: bool = True) -> Path:
    """The whole chain: map (triangulated when the model has no points), database global
    descriptors, codebook, query localization and, when the manifest has ground truth,
    evaluation. Caches (features, map, global descriptors, codebooks) live in `out_dir` and are
    shared by every configuration run there; results go to `run_dir` (default
    `out_dir/<localization label>-<fusion tag>`). Returns the summary.json (or, without ground
    truth, the results file)."""
    from .evaluate_cli import evaluate_files

    if isinstance(config, str):
        config = pipeline_preset(config)
    m = _manifest(manifest)
    out_dir = Path(out_dir)
    features = out_dir / FEATURES_DIR
    t0 = time.perf_counter()
    model = map_model(m, config, out_dir, triangulate)
    extract_local(m, config.feature, features, "db")
    db_globals = extract_global(m, config.global_descriptor, out_dir, "db", features)
    codebook = build_codebook_stage(model, config.feature, features, db_globals, config.fusion, out_dir)
    run_dir = Path(run_dir) if run_dir is not None else out_dir / f"{config.label}-{config.fusion.tag}"
    results = localize_queries(m, codebook, config.localizer, run_dir, config.method, feature_dir=features,
                               global_dir=out_dir, hloc_config=config.hloc, matcher_config=config.matcher,
                               label=config.label)
    (run_dir / "config.json").write_text(json.dumps({"manifest": str(m.source), "codebook": str(codebook),
                                                     "model": str(model), "config": asdict(config)},
                                                    indent=2, default=str) + "\n")
    logger.info("pipeline %s: %.1f s", config.label, time.perf_counter() - t0)
    if m.ground_truth is None:
        logger.warning("dataset %s has no ground truth: results not evaluated", m.name)
        return results
    return evaluate_files(results, m.ground_truth, run_dir, records_path=records_path(results),
                          model_path=model if plots else None, label=f"{config.label} {config.fusion.tag}",
                          plots=plots)


def fusion_config(base: FusionConfig, lambda_: float | None = None, truncation: str | None = None,
                  normalize: str | None = None, global_scale: str | None = None) -> FusionConfig:
    """`base` with the given fields replaced (None: keep); for CLI overrides."""
    changes = {}
    if lambda_ is not None:
        changes["lambda_"] = lambda_
    if truncation is not None:
        changes["truncation"] = TruncationConfig(name=truncation)
    if normalize is not None:
        changes["normalize"] = normalize
    if global_scale is not None:
        changes["global_scale"] = global_scale
    return replace(base, **changes)
