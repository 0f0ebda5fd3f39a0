"""Incremental map updates: new posed images join a triangulated map and its codebook store.

Real parts throughout: fountain-P11's database images (the default split, 7 images) with their
ground-truth poses, split into an initial map (5 images) and a later batch (the last 2, so that
the points seen only by the first images stay untouched); pycolmap SIFT at 640 px, COLMAP's
triangulators, real VLAD global descriptors fitted by the initial Ray build, the real Ray build
and reduce, the real Zarr store. Ground truths: the in-memory reference builder over the updated
model (the update must equal it), and a from-scratch triangulation + reference codebook over the
union (equal where both triangulate the same track).
"""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pycolmap
import pytest

from fuseloc.jobs.build import BuildConfig
from fuseloc.jobs.build_map import build_map
from fuseloc.jobs.cli import main
from fuseloc.jobs.update_map import update_map
from fuseloc.pipeline.codebook import build_codebook_from, codebook_fuser
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.global_features.base import GlobalConfig
from fuseloc.pipeline.global_features.registry import get_global_extractor
from fuseloc.pipeline.map_update import UPDATE_FILE, MapUpdateError, NewObservations
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import MapPaths, triangulate_map
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.colmap import add_posed_image, read_model, write_model
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.strecha import import_strecha

FEATURE = default_config("sift", max_keypoints=512, resize_max=640)
GLOBAL = GlobalConfig(name="vlad", num_clusters=8, local="sift", local_max_keypoints=512, resize_max=640)
CONFIG = BuildConfig(feature=FEATURE, global_=GLOBAL, fusion=FusionConfig(lambda_=0.5), chunk_points=32,
                     shard_images=2, actors_min=1, actors_max=1, fit_sample_images=None)


def _subset(reference: pycolmap.Reconstruction, names) -> pycolmap.Reconstruction:
    by_name = {im.name: im for im in reference.images.values()}
    rec = pycolmap.Reconstruction()
    for name in names:
        add_posed_image(rec, name, by_name[name].camera, by_name[name].cam_from_world())
    return rec


def _files(root) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture(scope="module")
def fountain(tmp_path_factory, strecha_root, ray_session):
    """The initial map (5 images), its codebook version v1, and the batch of 2 new images."""
    out = tmp_path_factory.mktemp("update_fountain")
    manifest = load_manifest(import_strecha(strecha_root / "fountain-P11", out / "dataset")).resolve()
    reference = read_model(manifest.model)
    names = sorted(im.name for im in reference.images.values())
    assert len(names) == 7
    initial, batch = names[:5], names[5:]
    features = out / "features"  # shared by all maps of the test (features are per image)
    model0 = triangulate_map(manifest.images, _subset(reference, initial), FEATURE, MatcherConfig("mnn"),
                             out / "map0", feature_dir=features)
    store_url = out / "store"
    info = json.loads(MapPaths(model0.parent).info.read_text())
    v1 = build_map(model0, manifest.images, store_url, CONFIG, feature_dir=info["features"], progress=False)
    return {"out": out, "images": manifest.images, "reference": reference, "names": names, "initial": initial,
            "batch": batch, "map0": model0.parent, "store": store_url, "v1": v1, "features": info["features"]}


@pytest.fixture(scope="module")
def updated(fountain):
    store = CodebookStore(fountain["store"])
    parent_data = fountain["store"] / store.manifest(fountain["v1"])["data"]
    before = _files(parent_data)
    parent_before = store.open(fountain["v1"]).to_codebook()
    v2 = update_map(fountain["map0"], _subset(fountain["reference"], fountain["batch"]), fountain["images"],
                    fountain["store"], fountain["out"] / "map1", config=CONFIG, progress=False)
    return {"v2": v2, "parent_before": parent_before, "parent_files": before, "parent_data": parent_data,
            "map1": fountain["out"] / "map1"}


def _globals(codebook, rec, features):
    """Every image's VLAD with the parent's fitted vocabulary (what the update must use)."""
    extractor = get_global_extractor(GLOBAL, state=codebook.global_state)
    store = FeatureStore(features)
    return {im.name: extractor.extract(None, store.get(im.name)) for im in rec.images.values()}


def test_update_adds_only_new_observations_and_shares_untouched_chunks(fountain, updated):
    store = CodebookStore(fountain["store"])
    v1, v2 = fountain["v1"], updated["v2"]
    assert store.versions() == [v1, v2] and store.manifest(v2)["parent"] == v1 and store.staging() == []

    # the parent is unchanged, bit for bit, and still readable
    assert _files(updated["parent_data"]) == updated["parent_files"]
    parent = store.open(v1).verify().to_codebook()
    for name in ("point_ids", "xyz", "sums", "counts", "descriptors", "db_global"):
        np.testing.assert_array_equal(getattr(parent, name), getattr(updated["parent_before"], name))

    child_reader = store.open(v2).verify()
    child = child_reader.to_codebook()
    changes = NewObservations.load(updated["map1"] / UPDATE_FILE)
    P, Q = parent.num_points, len(changes.new_point_ids)
    assert len(changes.touched_point_ids) > 0 and Q > 0 and child.num_points == P + Q
    # old rows keep their place; new points append, in id order
    np.testing.assert_array_equal(child.point_ids[:P], parent.point_ids)
    np.testing.assert_array_equal(child.point_ids[P:], changes.new_point_ids)
    np.testing.assert_array_equal(child.xyz[:P], parent.xyz)

    # counts of touched points grew by exactly their new observations; untouched ones are bit-identical
    old = np.isin(changes.point_ids, parent.point_ids)
    assert set(changes.image_ids[old].tolist()) <= set(changes.new_image_ids.tolist())
    # new points also observe old images' unmatched keypoints (fused from stored features)
    assert set(changes.image_ids[~old].tolist()) - set(changes.new_image_ids.tolist())
    added = np.zeros(P, np.int64)
    np.add.at(added, np.searchsorted(parent.point_ids, changes.point_ids[old]), 1)
    np.testing.assert_array_equal(child.counts[:P], parent.counts + added)
    touched = added > 0
    np.testing.assert_array_equal(parent.point_ids[touched], changes.touched_point_ids)
    np.testing.assert_array_equal(child.sums[:P][~touched], parent.sums[~touched])
    np.testing.assert_array_equal(child.descriptors[:P][~touched], parent.descriptors[~touched])
    assert (np.abs(child.sums[:P][touched] - parent.sums[touched]).max(axis=1) > 1e-3).all()  # and touched ones changed
    rec1 = read_model(updated["map1"] / "model")
    np.testing.assert_array_equal(child.counts[P:], [rec1.point3D(int(p)).track.length() for p in changes.new_point_ids])

    # database images: the parent's, then the new ones
    assert child.db_image_names.tolist() == parent.db_image_names.tolist() + fountain["batch"]
    np.testing.assert_array_equal(child.db_global[:len(parent.db_global)], parent.db_global)

    # chunks without touched points are the parent's files (hard links); the others were rewritten
    c = child_reader.chunk_points
    child_data = fountain["store"] / store.manifest(v2)["data"]
    touched_chunks = set((np.flatnonzero(touched) // c).tolist()) | set(range(P // c, -(-(P + Q) // c)))
    shared = 0
    for k in range(-(-(P + Q) // c)):
        a, b = updated["parent_data"] / "sums" / "c" / str(k) / "0", child_data / "sums" / "c" / str(k) / "0"
        if k in touched_chunks:
            assert b.stat().st_nlink == 1 and (not a.exists() or a.stat().st_ino != b.stat().st_ino)
        else:
            assert os.path.samestat(a.stat(), b.stat()) and b.stat().st_nlink == 2
            shared += 1
    assert shared >= 1 and len(touched_chunks) >= 2

    # the update equals the reference builder over the updated model (the same fused descriptors)
    want = build_codebook_from(rec1, FeatureStore(fountain["features"]), _globals(parent, rec1, fountain["features"]), codebook_fuser(child).config,
                               codebook_fuser(child).truncation, progress=False)
    np.testing.assert_array_equal(child.point_ids, want.point_ids)
    np.testing.assert_array_equal(child.counts, want.counts)
    np.testing.assert_allclose(child.sums, want.sums, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(child.db_global, want.db_global, rtol=1e-5, atol=1e-6)
    assert child.meta["num_observations"] == want.meta["num_observations"] == parent.meta["num_observations"] + len(changes.point_ids)
    assert child.meta["update"]["parent"] == v1 and child.meta["fusion"] == parent.meta["fusion"]


def test_update_agrees_with_a_from_scratch_build_where_the_tracks_agree(fountain, updated):
    """From scratch over the union: COLMAP's full triangulation (global refinement) + the
    reference codebook with the same global model. Points with the same track have the same
    codebook entry; the tracks themselves differ by triangulation order (see map_update)."""
    union = triangulate_map(fountain["images"], _subset(fountain["reference"], fountain["names"]), FEATURE,
                            MatcherConfig("mnn"), fountain["out"] / "scratch",
                            feature_dir=fountain["out"] / "features")
    store = CodebookStore(fountain["store"])
    child = store.open(updated["v2"]).to_codebook()
    rec_u, rec_s = read_model(updated["map1"] / "model"), read_model(union)
    scratch = build_codebook_from(rec_s, FeatureStore(fountain["features"]), _globals(child, rec_s, fountain["features"]),
                                  codebook_fuser(child).config, codebook_fuser(child).truncation, progress=False)

    def tracks(rec):
        return {frozenset((rec.image(e.image_id).name, e.point2D_idx) for e in p.track.elements): pid
                for pid, p in rec.points3D.items()}

    tu, ts = tracks(rec_u), tracks(rec_s)
    common = sorted(tu.keys() & ts.keys(), key=lambda t: tu[t])
    obs_u = set().union(*tu.keys())
    obs_s = set().union(*ts.keys())
    # most points and nearly all observations agree
    assert len(common) >= 0.6 * len(tu), (len(common), len(tu), len(ts))
    assert len(obs_u & obs_s) >= 0.9 * len(obs_u), (len(obs_u & obs_s), len(obs_u), len(obs_s))
    row_u = np.searchsorted(child.point_ids, [tu[t] for t in common])
    row_s = np.searchsorted(scratch.point_ids, [ts[t] for t in common])
    np.testing.assert_array_equal(child.counts[row_u], scratch.counts[row_s])
    np.testing.assert_allclose(child.sums[row_u], scratch.sums[row_s], rtol=1e-5, atol=1e-4)
    # positions: the scratch build's bundle adjustment moves them slightly (metres; scene ~10 m)
    dist = np.linalg.norm(child.xyz[row_u] - scratch.xyz[row_s], axis=1)
    assert np.median(dist) < 0.01 and np.percentile(dist, 95) < 0.1


def test_update_with_missing_pose_or_mismatched_camera_publishes_nothing(fountain, updated, tmp_path, capsys):
    store = CodebookStore(fountain["store"])
    versions = store.versions()
    # a pose-less image (its frame not registered)
    new = _subset(fountain["reference"], fountain["batch"][:1])
    new.deregister_frame(next(iter(new.images.values())).frame_id)
    with pytest.raises(MapUpdateError, match=f"'{fountain['batch'][0]}' has no pose"):  # names the image
        update_map(fountain["map0"], new, fountain["images"], fountain["store"], tmp_path / "nopose", fountain["v1"],
                   config=CONFIG)

    # a camera of half the image's size, through the CLI (exit 2, message names image and sizes)
    bad = pycolmap.Reconstruction()
    image = next(im for im in fountain["reference"].images.values() if im.name == fountain["batch"][0])
    cam = image.camera
    half = pycolmap.Camera(model=cam.model, width=cam.width // 2, height=cam.height // 2,
                           params=np.asarray(cam.params) / 2)
    add_posed_image(bad, image.name, half, image.cam_from_world())
    write_model(bad, tmp_path / "bad_model")
    code = main(["map", "update", str(fountain["map0"]), "--new-model", str(tmp_path / "bad_model"), "--images",
                 str(fountain["images"]), "--store", str(fountain["store"]), "--out", str(tmp_path / "badcam"), "--version", fountain["v1"]])
    err = capsys.readouterr().err
    assert code == 2 and "camera mismatched" in err and fountain["batch"][0] in err and f"{cam.width // 2} x" in err

    # an image already in the map
    with pytest.raises(MapUpdateError, match="already in the map"):
        update_map(fountain["map0"], _subset(fountain["reference"], fountain["initial"][:1]), fountain["images"],
                   fountain["store"], tmp_path / "dup", fountain["v1"], config=CONFIG)
    # the latest version is no longer the map0 codebook: an update of map0 must name its version
    with pytest.raises(MapUpdateError, match="was not built from the map"):
        update_map(fountain["map0"], _subset(fountain["reference"], fountain["batch"]), fountain["images"],
                   fountain["store"], tmp_path / "wrongparent", config=CONFIG)
    assert store.versions() == versions and store.staging() == []
    assert not any((tmp_path / d).exists() for d in ("nopose", "badcam", "dup", "wrongparent"))


def test_pairs_for_new_images_on_a_large_map_never_pair_two_old_images(fountain):
    """Above `exhaustive_up_to`, only the new images' neighbourhood is scored (poses only)."""
    from fuseloc.pipeline.map_update import pairs_for_new_images
    from fuseloc.pipeline.pairs import CovisibilityConfig

    union = _subset(fountain["reference"], fountain["names"])
    config = CovisibilityConfig(exhaustive_up_to=0, max_candidates=3, max_pairs_per_image=3)
    pairs = pairs_for_new_images(union, fountain["batch"], config)
    new = set(fountain["batch"])
    assert pairs and all(p[0] < p[1] and (p[0] in new or p[1] in new) for p in pairs)
    assert {n for p in pairs for n in p} >= new  # every new image is matched with something
    # exhaustive for small maps: each new image with every other image
    small = pairs_for_new_images(union, fountain["batch"])
    assert len(small) == len(fountain["batch"]) * (len(fountain["names"]) - 1) - 1


def test_an_updated_version_keeps_the_codebook_contract(fountain, updated):
    """The child records the map it now belongs to (the updated model, with the new images) and
    the same extractors as its parent, so every consumer (the vote needs the model, the query
    encoder the configs) works on it as on a fresh build."""
    from fuseloc.pipeline.covisibility import PointVisibility
    from fuseloc.pipeline.localize import Localizer, localizer_preset
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.storage.codebooks import open_codebook

    _, parent = open_codebook(fountain["store"], fountain["v1"])
    version, child = open_codebook(fountain["store"])
    assert version == updated["v2"]
    assert child.meta["local_features"]["model"] == str((updated["map1"] / "model").resolve())
    assert child.meta["local_features"]["config"] == parent.meta["local_features"]["config"]
    assert child.meta["global_descriptor"] == parent.meta["global_descriptor"]
    assert child.meta["fusion"] == parent.meta["fusion"] and child.meta["update"]["parent"] == fountain["v1"]
    visibility = PointVisibility.from_codebook(child)
    assert visibility.num_points == child.num_points and visibility.num_images == len(child.db_image_names)
    localizer = Localizer(child, localizer_preset("heavy-covis"))
    assert localizer.encoder.feature == QueryEncoder.from_codebook(parent).feature == FEATURE
