"""Map geometry on Ray (jobs/map_geometry.py) against the single-process path it shares its stages
with (pipeline/triangulation.py). Real parts: five of fountain-P11's database photographs with
their ground-truth poses, pycolmap SIFT at 480 px (512 keypoints: the equality of the two paths
does not depend on the resolution), mutual-NN matching, verification against the
known poses, COLMAP's triangulator, and the session's real local Ray cluster with two workers.

Tolerance of "the same model": the Ray path writes the same features (one file per image, the
same extractor) and its shards hand the database the same matches in the same pair order, so
COLMAP triangulates from an identical database: the tests require identical images, tracks
(as sets of (image, keypoint) observations) and counts, and point positions within 1e-6 scene
units. The positions are not compared bit for bit only because COLMAP's bundle adjustment runs
multi-threaded (Ceres), where a sum's order may change between runs; measured: equal to the bit.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import FuseLocError
from fuseloc.jobs.cli import main as cli_main
from fuseloc.jobs.map_geometry import GeometryConfig, ShardFailed, triangulate_map_on_ray
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import MapPaths, triangulate_map
from fuseloc.storage.colmap import add_posed_image, model_stats, read_model
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.pairs import read_pair_matches
from fuseloc.storage.strecha import import_strecha

FEATURE = default_config("sift", max_keypoints=512, resize_max=480)
MATCHER = MatcherConfig("mnn")
# 5 images, 10 pairs: 3 extraction shards (2 + 2 + 1 images), 3 matching shards (4 + 4 + 2 pairs)
GEOMETRY = GeometryConfig(actors=2, shard_images=2, shard_pairs=4, keep_work=True)


def _subset(reference: pycolmap.Reconstruction, names) -> pycolmap.Reconstruction:
    by_name = {im.name: im for im in reference.images.values()}
    rec = pycolmap.Reconstruction()
    for name in names:
        add_posed_image(rec, name, by_name[name].camera, by_name[name].cam_from_world())
    return rec


def _tracks(rec: pycolmap.Reconstruction) -> dict[frozenset, np.ndarray]:
    """{frozenset of (image name, point2D_idx): xyz} of every point."""
    names = {i: im.name for i, im in rec.images.items()}
    return {frozenset((names[e.image_id], e.point2D_idx) for e in p.track.elements): p.xyz
            for p in rec.points3D.values()}


def _assert_same_model(model, expected) -> None:
    rec, ref = read_model(model), read_model(expected)
    stats, ref_stats = model_stats(rec), model_stats(ref)
    assert ref_stats["points"] > 100  # a real model to compare, not two empty ones
    for key in ("registered_images", "points", "observations"):
        assert stats[key] == ref_stats[key], key
    assert sorted(im.name for im in rec.images.values()) == sorted(im.name for im in ref.images.values())
    tracks, ref_tracks = _tracks(rec), _tracks(ref)
    assert tracks.keys() == ref_tracks.keys()
    xyz = np.array([tracks[k] for k in ref_tracks])
    np.testing.assert_allclose(xyz, np.array(list(ref_tracks.values())), rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def scene(tmp_path_factory, strecha_root):
    out = tmp_path_factory.mktemp("ray-geometry")
    manifest = load_manifest(import_strecha(strecha_root / "fountain-P11", out / "dataset")).resolve()
    reference = read_model(manifest.model)
    names = sorted(im.name for im in reference.images.values())[:5]
    reference = _subset(reference, names)
    single = triangulate_map(manifest.images, reference, FEATURE, MATCHER, out / "single")
    return {"out": out, "manifest": manifest.source, "images": manifest.images, "reference": reference, "names": names, "single": single}


@pytest.fixture(scope="module")
def ray_run(scene, ray_session):
    model = triangulate_map_on_ray(scene["images"], scene["reference"], FEATURE, MATCHER, scene["out"] / "ray",
                                   geometry=GEOMETRY, progress=False)
    return model


def _info(model) -> dict:
    return json.loads(MapPaths(model.parent).info.read_text())


def test_ray_model_equals_the_single_process_model(scene, ray_run):
    _assert_same_model(ray_run, scene["single"])
    single, ray = _info(scene["single"]), _info(ray_run)
    for key in ("pairs", "matches", "verified_matches"):
        assert ray[key] == single[key], key
    assert ray["pairs"] == 10
    # the workers extracted every image (a fresh store), the same features as in process
    ray_store, single_store = FeatureStore(ray["features"]), FeatureStore(single["features"])
    assert ray_store.root != single_store.root and ray_store.names() == scene["names"]
    for name in scene["names"]:
        np.testing.assert_array_equal(ray_store.get(name).keypoints, single_store.get(name).keypoints)
    geometry = ray["geometry"]
    assert geometry["extract"] == {"shards": 3, "done_before": 0}
    assert geometry["match"] == {"shards": 3, "done_before": 0}
    assert set(ray["stages"]) >= {"extract", "match", "database", "triangulate"}
    assert ray["stages"]["extract"]["cpu_s"] > 0  # the workers' CPU is counted


def test_resume_after_lost_and_corrupt_shards(scene, ray_run):
    """A run that lost two feature files (of different shards), one match shard and has another
    truncated redoes exactly those shards and gives the same model."""
    root = MapPaths(ray_run.parent).root
    store = FeatureStore(_info(ray_run)["features"])
    shards = sorted((root / "geometry" / "matches").glob("shard-*.npz"))
    assert len(shards) == 3
    rows, _ = read_pair_matches(shards[0])
    assert [(a, b) for a, b, *_ in rows] == [tuple(p) for p in _pairs(root)[:4]]
    store.path(scene["names"][0]).unlink()  # extraction shard 0
    store.path(scene["names"][4]).unlink()  # extraction shard 2
    shards[1].unlink()
    shards[2].write_bytes(shards[2].read_bytes()[:100])  # a torn file (what atomic writes prevent)
    model = triangulate_map_on_ray(scene["images"], scene["reference"], FEATURE, MATCHER, scene["out"] / "ray",
                                   geometry=GEOMETRY, progress=False)
    assert model == ray_run
    geometry = _info(model)["geometry"]
    assert geometry["extract"] == {"shards": 3, "done_before": 1}
    assert geometry["match"] == {"shards": 3, "done_before": 1}
    _assert_same_model(model, scene["single"])


def _pairs(root) -> list[list[str]]:
    return [line.split() for line in (root / "pairs.txt").read_text().splitlines()]


def test_a_failed_shard_is_a_clear_error(scene, ray_session, tmp_path, capsys):
    images = tmp_path / "images"
    for name in scene["names"]:
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        (images / name).symlink_to(scene["images"] / name)
    bad = scene["names"][0]  # extraction shard 0 (and the first image the single process reads)
    (images / bad).unlink()
    (images / bad).write_bytes(b"not a jpeg")
    with pytest.raises(ShardFailed, match=rf"extract shard 0 \(2 images from {bad}\): .*cannot read image .*{bad}"):
        triangulate_map_on_ray(images, scene["reference"], FEATURE, MATCHER, tmp_path / "maps",
                               geometry=GEOMETRY, progress=False)
    assert (tmp_path / "maps" / f"map-{FEATURE.tag}-mnn").is_dir()  # the run folder exists, unfinished
    assert not MapPaths(tmp_path / "maps" / f"map-{FEATURE.tag}-mnn").complete
    with pytest.raises(FuseLocError, match="actors must be >= 0"):
        GeometryConfig(actors=-1)
    code = cli_main(["map", "triangulate", str(scene["manifest"]), "--feature", "sift", "--actors", "-1",
                     "--out", str(tmp_path / "cli")])
    assert code != 0 and "actors must be >= 0" in capsys.readouterr().err
    # the same images in process: the same error, without the shard
    shutil.rmtree(tmp_path / "maps")
    with pytest.raises(FuseLocError, match=rf"cannot read image .*{bad}"):
        triangulate_map_on_ray(images, scene["reference"], FEATURE, MATCHER, tmp_path / "maps",
                               geometry=GeometryConfig(actors=0), progress=False)
