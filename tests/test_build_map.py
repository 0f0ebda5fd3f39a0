"""The distributed map build (Ray Data actors -> Arrow partials -> range reduce -> Zarr store).

Real parts throughout: a real triangulated map of fountain-P11's database images (pycolmap SIFT,
known poses), real VLAD global descriptors fitted in the driver, a real local Ray cluster (the
session's `ray_session`), real Arrow spill files and the real codebook store. The ground truth
is the in-memory reference builder (pipeline/codebook.py) and, on the synthetic path, numpy.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fuseloc.core.errors import ConfigError
from fuseloc.jobs.build import BuildConfig, SyntheticObservations
from fuseloc.jobs.build.reduce import reduce_range
from fuseloc.jobs.build.spill import SpillDir, SpillMismatchError, preaggregate
from fuseloc.jobs.build_map import (
    build_from_observations,
    build_map,
    plan_image_build,
    run_image_shards,
    run_observation_shards,
    write_point_tables,
)
from fuseloc.jobs.cli import main
from fuseloc.pipeline.codebook import build_codebook_from, codebook_fuser
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.global_features.base import GlobalConfig
from fuseloc.pipeline.global_features.registry import get_global_extractor
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import (
    MapPaths,
    TriangulationConfig,
    triangulate_map,
)
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.colmap import read_model
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.strecha import import_strecha

FEATURE = default_config("sift", max_keypoints=768, resize_max=640)
# VLAD over the map's own SIFT features: the actors hand them to it instead of running ALIKED
GLOBAL = GlobalConfig(name="vlad", num_clusters=8, local="sift", local_max_keypoints=768, resize_max=640)


def _config(lam: float, **changes) -> BuildConfig:
    base = BuildConfig(feature=FEATURE, global_=GLOBAL, fusion=FusionConfig(lambda_=lam), chunk_points=128,
                       shard_images=2, actors_min=1, actors_max=1, keep_spill=True)
    return replace(base, **changes)


@pytest.fixture(scope="module")
def fountain(tmp_path_factory, strecha_root):
    """fountain-P11's database split (every image but i % 3 == 1), triangulated with SIFT."""
    out = tmp_path_factory.mktemp("build_fountain")
    manifest = load_manifest(import_strecha(strecha_root / "fountain-P11", out / "dataset")).resolve()
    model = triangulate_map(manifest.images, manifest.model, FEATURE, MatcherConfig("mnn"), out / "maps",
                            config=TriangulationConfig())
    info = json.loads(MapPaths(model.parent).info.read_text())
    rec = read_model(model)
    assert rec.num_images() == 7 and rec.num_points3D() > 400
    return {"out": out, "images": manifest.images, "model": model, "rec": rec, "features": info["features"]}


def _reference(fountain, reader, fusion: FusionConfig | None = None):
    """The in-memory reference codebook, with the global model and truncation the build fitted."""
    built = reader.to_codebook()
    extractor = get_global_extractor(GLOBAL, state=built.global_state)
    store = FeatureStore(fountain["features"])
    rec = fountain["rec"]
    globals_ = {im.name: extractor.extract(None, store.get(im.name)) for im in rec.images.values()}
    return build_codebook_from(rec, store, globals_, fusion or codebook_fuser(built).config, codebook_fuser(built).truncation, progress=False)


def _assert_equal_codebooks(got, want):
    np.testing.assert_array_equal(got.point_ids, want.point_ids)
    np.testing.assert_array_equal(got.xyz, want.xyz)
    np.testing.assert_array_equal(got.counts, want.counts)
    np.testing.assert_allclose(got.sums, want.sums, rtol=1e-5, atol=1e-5)
    # fp16 tolerance: a sum in another order may round to the neighbouring float16
    np.testing.assert_allclose(got.descriptors.astype(np.float32), want.descriptors.astype(np.float32),
                               rtol=2e-3, atol=1e-4)
    np.testing.assert_array_equal(got.db_image_names, want.db_image_names)
    np.testing.assert_allclose(got.db_global, want.db_global, rtol=1e-6, atol=1e-7)
    assert got.meta["fusion"] == want.meta["fusion"]
    assert got.meta["num_observations"] == want.meta["num_observations"]


@pytest.mark.parametrize("lam", [1.0, 0.5])
def test_ray_build_equals_reference_builder(ray_session, fountain, tmp_path, lam):
    # lambda 0.5 reuses the map's FeatureStore; lambda 1 gets a store that lacks one image, whose
    # features an actor extracts itself (and VLAD's fit sample avoids it)
    feature_dir = Path(fountain["features"])
    if lam == 1.0:
        feature_dir = tmp_path / "features"
        names = sorted(im.name for im in fountain["rec"].images.values())
        for name in names[:3] + names[4:]:  # the 2-image fit sample is the first and the last
            (feature_dir / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(FeatureStore(fountain["features"]).path(name), FeatureStore(feature_dir).path(name))
        assert names[3] not in FeatureStore(feature_dir)
    config = _config(lam, fit_sample_images=None if lam < 1 else 2)
    version = build_map(fountain["model"], fountain["images"], tmp_path / "store", config,
                        feature_dir=feature_dir, progress=False)
    store = CodebookStore(tmp_path / "store")
    assert store.versions() == [version]
    reader = store.open().verify()
    got = reader.to_codebook()
    assert got.num_points == fountain["rec"].num_points3D() and reader.chunk_points == 128
    assert len(reader.chunk_ranges()) >= 2  # several reduce ranges
    want = _reference(fountain, reader)
    _assert_equal_codebooks(got, want)
    if lam < 1:  # the global part really moved the descriptors away from the local mean
        vanilla = _reference(fountain, reader, FusionConfig(lambda_=1.0))
        assert np.abs(got.mean_descriptors() - vanilla.mean_descriptors()).max() > 1e-2
    record = json.loads((tmp_path / "store.spill" / "build.json").read_text())
    assert record["version"] == version and record["map"]["shards"] == 4 and record["map"]["skipped_shards"] == 0


def test_a_fitted_truncation_has_its_own_larger_sample(fountain, tmp_path):
    """The default fusion's `pcaw` projection needs more images than a VLAD vocabulary: with the
    vocabulary fitted on 2 of the 7 database images, the truncation is still fitted on all 7
    (the default `truncation_fit_images` covers them), as the reference builder fits it; with
    `truncation_fit_images=2` it has a single direction of variance."""
    from fuseloc.pipeline.features.registry import feature_spec
    from fuseloc.pipeline.fusion import DEFAULT_FUSION, Truncation, make_truncation

    assert DEFAULT_FUSION.truncation.name == "pcaw"
    config = _config(DEFAULT_FUSION.lambda_, fusion=DEFAULT_FUSION, fit_sample_images=2)  # the default fusion as shipped
    plan = plan_image_build(fountain["model"], fountain["images"], tmp_path / "store", config,
                            fountain["features"], tmp_path / "spill")
    assert plan.meta["build"]["fit_sample_images"] == 2 and plan.meta["build"]["truncation_fit_images"] == 7
    extractor = get_global_extractor(GLOBAL, state=plan.global_state)
    store = FeatureStore(fountain["features"])
    names = sorted(im.name for im in fountain["rec"].images.values())
    db = np.stack([extractor.extract(None, store.get(n)) for n in names])
    want = make_truncation(DEFAULT_FUSION.truncation, db.shape[1], feature_spec(FEATURE.name).dim).fit(db)
    got = Truncation.from_state(plan.truncation_state)
    np.testing.assert_allclose(got.apply(db), want.apply(db), rtol=1e-4, atol=1e-5)
    assert np.count_nonzero(np.abs(got.apply(db)).max(axis=0) > 1e-6) == 6  # 7 images: 6 directions

    few = plan_image_build(fountain["model"], fountain["images"], tmp_path / "store2",
                           replace(config, truncation_fit_images=2), fountain["features"], tmp_path / "spill2")
    assert np.count_nonzero(np.abs(Truncation.from_state(few.truncation_state).apply(db)).max(axis=0) > 1e-6) == 1
    with pytest.raises(ConfigError, match="truncation_fit_images"):
        replace(config, truncation_fit_images=1)


def test_killed_image_build_resumes_without_redoing_finished_shards(ray_session, fountain, tmp_path):
    config = _config(0.5)
    store_url, spill_dir = tmp_path / "store", tmp_path / "spill"
    # a "killed" run: planned, and only shards 0 and 2 finished
    plan = plan_image_build(fountain["model"], fountain["images"], store_url, config, fountain["features"], spill_dir)
    assert plan.num_shards == 4
    run_image_shards(plan, config, shards=[0, 2], progress=False)
    spill = SpillDir(spill_dir)
    tokens = {s: spill.shard_done(s)["token"] for s in (0, 2)}
    assert spill.shard_done(1) is None and spill.shard_done(3) is None
    # ...and a half-written, unmarked shard 1 partial: the redo must overwrite it, not add to it
    (spill.root / "partials" / "range-000000").mkdir(parents=True, exist_ok=True)
    partial = spill.partial(0, 1)
    partial.write_bytes(b"torn write")

    version = build_map(fountain["model"], fountain["images"], store_url, config, fountain["features"], spill_dir,
                        progress=False)
    record = json.loads((spill_dir / "build.json").read_text())
    assert record["map"]["shards"] == 2 and record["map"]["skipped_shards"] == 2  # only 1 and 3 ran
    assert {s: spill.shard_done(s)["token"] for s in (0, 2)} == tokens  # markers of finished shards untouched
    assert all(spill.shard_done(s) is not None for s in range(4))
    reader = CodebookStore(store_url).open(version)
    _assert_equal_codebooks(reader.to_codebook(), _reference(fountain, reader))
    # a re-run of a published build (kept spill) returns its version without work
    assert build_map(fountain["model"], fountain["images"], store_url, config, fountain["features"], spill_dir,
                     progress=False) == version
    # another configuration may not reuse this spill folder
    with pytest.raises(SpillMismatchError, match="belongs to another build"):
        plan_image_build(fountain["model"], fountain["images"], store_url, _config(0.3), fountain["features"],
                         spill_dir)


def _numpy_sums(source: SyntheticObservations) -> tuple[np.ndarray, np.ndarray]:
    sums = np.zeros((source.num_points, source.dim), np.float64)
    counts = np.zeros(source.num_points, np.int64)
    for shard in range(source.num_shards):
        ids, desc = source.shard(shard)
        dense = source.dense_index(ids)
        np.add.at(sums, dense, desc)
        counts += np.bincount(dense, minlength=source.num_points)
    return sums, counts


def test_synthetic_build_gives_exact_sums_and_counts(ray_session, tmp_path):
    source = SyntheticObservations(num_points=3000, observations_per_point=4, dim=8, seed=3,
                                   shard_observations=2500, integer_values=True)  # 5 shards, 12 ranges
    config = BuildConfig(chunk_points=256)
    version = build_from_observations(source, tmp_path / "store", config, tmp_path / "spill", progress=False,
                                      meta={"what": "synthetic"})
    assert not (tmp_path / "spill").exists()  # spill removed after publishing (keep_spill=False)
    reader = CodebookStore(tmp_path / "store").open(version).verify()
    sums, counts = _numpy_sums(source)
    np.testing.assert_array_equal(reader.point_ids[...], 3 * np.arange(3000) + 1)
    np.testing.assert_array_equal(reader.counts[...], counts)
    np.testing.assert_array_equal(reader.sums[...], sums.astype(np.float32))  # integers: exact in any order
    np.testing.assert_array_equal(reader.descriptors[...], (sums / counts[:, None]).astype(np.float32).astype(np.float16))
    assert reader.meta["what"] == "synthetic" and reader.meta["num_observations"] == 12000


def test_synthetic_build_resumes_shards_and_ranges(ray_session, tmp_path):
    source = SyntheticObservations(num_points=2000, observations_per_point=3, dim=4, seed=1, shard_observations=1500)
    config = BuildConfig(chunk_points=512, keep_spill=True)
    store_url, spill = str(tmp_path / "store"), SpillDir(tmp_path / "spill")
    record = spill.claim(f"obs-{config.fingerprint()}-{source.fingerprint()}", store_url)
    write_point_tables(spill, source.num_points, config.chunk_points, source.points, source.expected_counts)
    run_observation_shards(source, spill, config, shards=[1, 3], progress=False)
    tokens = {s: spill.shard_done(s)["token"] for s in (1, 3)}
    run_observation_shards(source, spill, config, progress=False)  # the rest: the map stage completes
    # a reducer that wrote range 2 before the job died: stage the version, write that range only
    store = CodebookStore(store_url)
    writer = store.begin(source.num_points, source.dim, meta={}, chunk_points=config.chunk_points)
    record["staging_id"] = writer.staging_id
    spill.write_record(record)
    reduce_range(writer, spill, 2, 1024, 1536)
    assert len(writer.missing_ranges()) == 3

    version = build_from_observations(source, store_url, config, spill.root, progress=False)
    record = spill.read_record()
    assert record["map"]["shards"] == 0 and record["map"]["skipped_shards"] == source.num_shards == 4
    assert {s: spill.shard_done(s)["token"] for s in (1, 3)} == tokens
    assert record["reduce"]["ranges"] == 3 and record["reduce"]["skipped_ranges"] == 1
    sums, counts = _numpy_sums(source)
    reader = store.open(version)
    np.testing.assert_array_equal(reader.counts[...], counts)
    np.testing.assert_allclose(reader.sums[...], sums, rtol=1e-5, atol=1e-6)


def test_preaggregate_and_lost_observations_are_caught(tmp_path):
    dense = np.array([5, 1, 5, 2, 1, 5])
    desc = np.arange(12, dtype=np.float32).reshape(6, 2)
    points, counts, sums = preaggregate(dense, desc)
    np.testing.assert_array_equal(points, [1, 2, 5])
    np.testing.assert_array_equal(counts, [2, 1, 3])
    np.testing.assert_array_equal(sums, [[2 + 8, 3 + 9], [6, 7], [0 + 4 + 10, 1 + 5 + 11]])

    # a range whose partials miss observations (a lost shard) fails loudly instead of publishing
    source = SyntheticObservations(num_points=100, observations_per_point=2, dim=2, shard_observations=100)
    spill = SpillDir(tmp_path / "spill")
    write_point_tables(spill, 100, 100, source.points, source.expected_counts)
    from fuseloc.jobs.build.spill import spill_partials
    ids, desc = source.shard(0)  # only the first of two shards
    spill_partials(spill, 0, source.dense_index(ids), desc, 100, 100)
    writer = CodebookStore(tmp_path / "store").begin(100, 2, meta={}, chunk_points=100)
    with pytest.raises(Exception, match="has 1 fused observations but its track has 2"):
        reduce_range(writer, spill, 0, 0, 100)
    assert writer.missing_ranges() == [(0, 100)]


def test_cli_map_build(ray_session, fountain, tmp_path, capsys):
    rc = main(["map", "build", str(fountain["model"]), "--images", str(fountain["images"]),
               "--store", str(tmp_path / "store"), "--feature", "sift", "--max-keypoints", "768",
               "--resize-max", "640", "--feature-dir", fountain["features"], "--vlad-clusters", "8",
               "--fusion", "vanilla", "--chunk-points", "1024", "--shard-images", "4", "--actors", "1"])
    assert rc == 0
    version = capsys.readouterr().out.strip().splitlines()[-1]
    reader = CodebookStore(tmp_path / "store").open(version)
    assert reader.meta["fusion"]["lambda_"] == 1.0 and reader.num_points == fountain["rec"].num_points3D()
    assert not (tmp_path / "store.spill").exists()
    # a store URL without a spill folder is a clear error
    assert main(["map", "build", str(fountain["model"]), "--images", str(fountain["images"]),
                 "--store", "memory://x", "--feature", "sift"]) == 2


def test_features_that_do_not_match_the_model_fail_the_build(ray_session, fountain, tmp_path):
    """An actor's error reaches the caller as the specific FuseLocError (not a Ray wrapper), and
    nothing is published."""
    from fuseloc.core.codebook import CodebookError
    from fuseloc.core.features import LocalFeatures

    source = FeatureStore(fountain["features"])
    moved = FeatureStore(tmp_path / "features")
    names = sorted(im.name for im in fountain["rec"].images.values())
    for name in names:
        f = source.get(name)
        if name == names[-1]:  # keypoints one pixel off: not the ones the model's tracks index
            f = LocalFeatures(f.keypoints + 1.0, f.descriptors, f.scores, f.image_size, f.meta)
        moved.put(name, f)
    with pytest.raises(CodebookError, match="features and model do not match"):
        build_map(fountain["model"], fountain["images"], tmp_path / "store", _config(0.5), moved.root,
                  progress=False)
    assert CodebookStore(tmp_path / "store").versions() == []
