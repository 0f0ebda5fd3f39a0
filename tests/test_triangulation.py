"""Map geometry: pairs from covisibility, pair files, triangulation from known poses, attaching
features to an SfM model. Real data: fountain-P11's database split (7 images), pycolmap SIFT at
800 px, COLMAP's triangulator."""
from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import FormatError, FuseLocError
from fuseloc.core.geometry import project, rigid
from fuseloc.jobs.cli import main as cli_main
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.pairs import CovisibilityConfig, pairs_from_covisibility
from fuseloc.pipeline.sfm_attach import assign_nearest, attach_features_to_model
from fuseloc.pipeline.triangulation import (
    MapPaths,
    TriangulationConfig,
    resize_factor,
    triangulate_map,
)
from fuseloc.storage.colmap import add_posed_image, model_stats, read_model
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.pairs import read_pair_matches, read_pairs, write_pair_matches, write_pairs
from fuseloc.storage.strecha import import_strecha

FEATURE = default_config("sift", max_keypoints=1024, resize_max=800)
MATCHER = MatcherConfig("mnn")
# a final filter at 2 px (detector pixels) so the known-pose check below can hold for every observation
CONFIG = TriangulationConfig(final_max_reproj_error=2.0)


@pytest.fixture(scope="module")
def fountain(tmp_path_factory, strecha_root):
    out = tmp_path_factory.mktemp("fountain")
    manifest = load_manifest(import_strecha(strecha_root / "fountain-P11", out / "dataset")).resolve()
    model = triangulate_map(manifest.images, manifest.model, FEATURE, MATCHER, out / "maps", config=CONFIG)
    info = json.loads(MapPaths(model.parent).info.read_text())
    return {
        "out": out, "manifest": manifest, "model": model, "rec": read_model(model),
        "reference": read_model(manifest.model), "store": FeatureStore(info["features"]), "info": info,
    }


def _observations(rec: pycolmap.Reconstruction, image: pycolmap.Image):
    """(point2D indices [K], observed xy [K x 2], point xyz [K x 3]) of an image's observations."""
    idx = [i for i, p in enumerate(image.points2D) if p.has_point3D()]
    xy = np.array([image.points2D[i].xy for i in idx]).reshape(-1, 2)
    xyz = np.array([rec.points3D[image.points2D[i].point3D_id].xyz for i in idx]).reshape(-1, 3)
    return np.array(idx, dtype=np.int64), xy, xyz


# -- triangulation ---------------------------------------------------------------------------

def test_triangulated_fountain_is_accurate(fountain):
    rec, ref = fountain["rec"], fountain["reference"]
    stats = model_stats(rec)
    scale = resize_factor(FEATURE, ref)
    assert scale == pytest.approx(3072 / 800)
    assert fountain["model"].parent.name == "map-sift-k1024-r800-mnn"
    assert stats["registered_images"] == ref.num_images() == 7
    assert stats["points"] > 300
    assert stats["mean_track_length"] > 2.5
    # mean reprojection error in full-resolution pixels, and at the 800 px the detector saw
    assert stats["mean_reprojection_error_px"] / scale < 1.5
    assert stats["mean_reprojection_error_px"] < 3.0
    # the single-process stages, timed in map.json
    assert set(fountain["info"]["stages"]) == {"plan", "extract", "match+database", "triangulate"}
    for image in rec.images.values():  # the poses stay the imported ones, exactly
        ref_image = ref.find_image_with_name(image.name)
        assert np.allclose(image.cam_from_world().matrix(), ref_image.cam_from_world().matrix(), atol=1e-9)


def test_observations_are_stored_keypoints_and_reproject_with_known_poses(fountain):
    rec, ref, store = fountain["rec"], fountain["reference"], fountain["store"]
    scale = resize_factor(FEATURE, ref)
    n_obs = 0
    for image in rec.images.values():
        features = store.get(image.name)
        # every keypoint is a point2D, in store order: point2D_idx indexes the stored features
        assert image.num_points2D() == len(features)
        idx, xy, xyz = _observations(rec, image)
        np.testing.assert_allclose(xy, features.keypoints[idx], atol=1e-3)
        # ground-truth projection with the imported poses and intrinsics (not the output model's)
        ref_image = ref.find_image_with_name(image.name)
        pix, depth = project(ref_image.camera, ref_image.cam_from_world(), xyz)
        err = np.linalg.norm(pix - features.keypoints[idx], axis=1)
        assert (depth > 0).all()
        assert err.max() < 2.0 * scale, image.name  # 2 px at 800 px (the final filter)
        assert np.median(err) < 1.0 * scale
        n_obs += len(idx)
    assert n_obs == model_stats(rec)["observations"]


def test_triangulate_from_pair_file_and_cli(fountain, tmp_path, capsys):
    """A pair file restricts matching; the CLI reuses the stored features (no re-extraction)."""
    names = sorted(im.name for im in fountain["reference"].images.values())
    pair_file = write_pairs([(a, b) for a, b in zip(names, names[1:])], tmp_path / "pairs.txt")
    features_root = fountain["model"].parent / "features"
    code = cli_main(["map", "triangulate", str(fountain["manifest"].source), "--feature", "sift",
                     "--max-keypoints", "1024", "--resize-max", "800", "--pairs", str(pair_file),
                     # the fixture's CONFIG (COLMAP's track settings), so the point counts compare
                     "--no-two-view-tracks", "--min-inliers", str(CONFIG.min_inliers),
                     "--final-max-reproj-error", str(CONFIG.final_max_reproj_error),
                     "--feature-dir", str(features_root), "--out", str(tmp_path / "maps")])
    assert code == 0
    model = tmp_path / "maps" / "map-sift-k1024-r800-mnn" / "model"
    assert str(model) in capsys.readouterr().out
    rec = read_model(model)
    assert read_pairs(model.parent / "pairs.txt") == [(a, b) for a, b in zip(names, names[1:])]
    # only consecutive pairs: fewer points than exhaustive matching, but still a map
    assert 100 < rec.num_points3D() < fountain["rec"].num_points3D() + 200


def test_triangulate_rejects_unknown_pair_names(fountain, tmp_path):
    pair_file = tmp_path / "pairs.txt"
    names = sorted(im.name for im in fountain["reference"].images.values())
    pair_file.write_text(f"{names[0]} {names[1]}\n{names[0]} nowhere/0001.jpg\n")
    with pytest.raises(FormatError, match=r"pairs\.txt:2: unknown image 'nowhere/0001.jpg'"):
        triangulate_map(fountain["manifest"].images, fountain["manifest"].model, FEATURE, MATCHER,
                        tmp_path / "maps", pairs=pair_file, feature_dir=fountain["model"].parent / "features")


# -- attaching features to an SfM model ------------------------------------------------------

def _perturbed_sfm(rec: pycolmap.Reconstruction, noise_px: float, seed: int = 0):
    """A copy of `rec` that looks like someone else's SfM: each image keeps only its observed
    points2D, shuffled, moved by uniform noise of up to `noise_px`. Returns (model, truth) with
    truth[(point3D_id, image_id)] = the original keypoint's xy."""
    rng = np.random.default_rng(seed)
    sfm = pycolmap.Reconstruction(rec)
    sfm.delete_all_points2D_and_points3D()
    tracks: dict[int, list[tuple[int, int]]] = {}
    truth = {}
    for image in rec.images.values():
        idx, xy, _ = _observations(rec, image)
        order = rng.permutation(len(idx))
        points = []
        for new, old in enumerate(order):
            pid = image.points2D[int(idx[old])].point3D_id
            truth[(pid, image.image_id)] = xy[old]
            points.append(pycolmap.Point2D(xy[old] + rng.uniform(-noise_px, noise_px, 2)))
            tracks.setdefault(pid, []).append((image.image_id, new))
        sfm.image(image.image_id).points2D = pycolmap.Point2DList(points)
    for pid, elements in tracks.items():
        point = pycolmap.Point3D()
        point.xyz = rec.points3D[pid].xyz
        point.track = pycolmap.Track([pycolmap.TrackElement(i, k) for i, k in elements])
        sfm.add_point3D_with_id(pid, point)
    return sfm, truth


def test_attach_recovers_tracks_after_subpixel_noise(fountain, tmp_path):
    rec = fountain["rec"]
    sfm, truth = _perturbed_sfm(rec, noise_px=0.7)
    sfm_dir = tmp_path / "sfm"
    sfm_dir.mkdir()
    sfm.write_binary(str(sfm_dir))
    # a fresh detection (new feature folder), 5 px radius in original pixels
    model = attach_features_to_model(fountain["manifest"].images, sfm_dir, FEATURE, tmp_path / "out", radius_px=5.0)
    out = read_model(model)
    store = FeatureStore(json.loads((model.parent / "map.json").read_text())["features"])
    assert store.root != fountain["store"].root

    assert out.num_points3D() >= 0.98 * rec.num_points3D()
    survived = [pid for pid in rec.points3D if out.exists_point3D(pid)]
    same_length = sum(out.points3D[pid].track.length() == rec.points3D[pid].track.length() for pid in survived)
    assert same_length >= 0.97 * len(survived)
    n_right = n_total = 0
    for pid in survived:
        np.testing.assert_array_equal(out.points3D[pid].xyz, rec.points3D[pid].xyz)
        for el in out.points3D[pid].track.elements:
            image = out.image(el.image_id)
            kp = store.get(image.name).keypoints[el.point2D_idx]
            # point2D ids index the new store, and land on the keypoint the observation came from
            np.testing.assert_allclose(image.points2D[el.point2D_idx].xy, kp, atol=1e-3)
            n_right += np.linalg.norm(kp - truth[(pid, el.image_id)]) < 1e-2
            n_total += 1
    assert n_right >= 0.99 * n_total
    assert model_stats(out)["mean_reprojection_error_px"] < 1.05 * model_stats(rec)["mean_reprojection_error_px"]


def test_assign_nearest_is_one_to_one_and_bounded():
    keypoints = np.array([[10.0, 10.0], [20.0, 10.0], [100.0, 100.0]])
    observations = np.array([[10.5, 10.0], [11.0, 10.0], [50.0, 50.0], [19.0, 10.0]])
    # obs 0 takes keypoint 0 (0.5 px); obs 1 loses it and has nothing else within 5 px;
    # obs 2 has nothing near; obs 3 takes keypoint 1
    np.testing.assert_array_equal(assign_nearest(observations, keypoints, 5.0), [0, -1, -1, 1])
    # with a wider radius the loser falls back to its second-nearest free keypoint
    np.testing.assert_array_equal(assign_nearest(observations[:2], keypoints, 10.0), [0, 1])
    assert assign_nearest(observations, np.zeros((0, 2)), 5.0).tolist() == [-1, -1, -1, -1]


# -- pairs -----------------------------------------------------------------------------------

def _look_at(center, target, up=(0.0, -1.0, 0.0)) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at `center` whose optical axis (+z) points at `target`."""
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return rigid(R, -R @ np.asarray(center, float))


def _constructed_rig() -> pycolmap.Reconstruction:
    """Seven pinhole cameras (1000 x 750, f = 800): a row of four looking at a wall 10 m ahead,
    one beside them rolled, one facing backwards, one 60 m to the side looking ahead."""
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=1000, height=750, params=[800, 800, 500, 375])
    target = np.array([0.0, 0.0, 10.0])
    for i, x in enumerate([-1.5, -0.5, 0.5, 1.5]):
        add_posed_image(rec, f"row{i}.jpg", camera, _look_at(np.array([x, 0.0, 0.0]), target))
    add_posed_image(rec, "rolled.jpg", camera, _look_at(np.array([0.0, 1.0, 0.0]), target, up=(1.0, -1.0, 0.0)))
    add_posed_image(rec, "backwards.jpg", camera, _look_at(np.array([0.0, 0.0, -0.5]), np.array([0.0, 0.0, -10.0])))
    add_posed_image(rec, "aside.jpg", camera, _look_at(np.array([60.0, 0.0, 0.0]), np.array([60.0, 0.0, 10.0])))
    return rec


def test_covisibility_pairs_on_constructed_cameras():
    rec = _constructed_rig()
    pairs = set(pairs_from_covisibility(rec, exhaustive=False))
    row = [f"row{i}.jpg" for i in range(4)]
    for a, b in [(row[0], row[1]), (row[1], row[2]), (row[2], row[3]), (row[0], row[3])]:
        assert (a, b) in pairs
    assert ("rolled.jpg", row[1]) in pairs
    for name in ("backwards.jpg", "aside.jpg"):
        assert not [p for p in pairs if name in p], name
    # one partner per image: the nearest neighbours in the row, not the far end
    best = set(pairs_from_covisibility(rec, exhaustive=False, max_pairs_per_image=1))
    assert (row[0], row[1]) in best and (row[0], row[3]) not in best
    # a distance limit keeps only neighbours closer than 1.5 m
    near = set(pairs_from_covisibility(rec, exhaustive=False, config=CovisibilityConfig(max_center_distance=1.5)))
    assert (row[0], row[1]) in near and (row[0], row[2]) not in near
    # small maps are matched exhaustively unless told otherwise
    assert len(pairs_from_covisibility(rec)) == 7 * 6 // 2


# -- pair files ------------------------------------------------------------------------------

def test_pair_file_round_trip_and_errors(tmp_path):
    path = write_pairs([("a/0.jpg", "a/1.jpg"), ("a/1.jpg", "b/2.jpg")], tmp_path / "pairs.txt")
    assert read_pairs(path) == [("a/0.jpg", "a/1.jpg"), ("a/1.jpg", "b/2.jpg")]
    path.write_text("# comment\na/0.jpg a/1.jpg\n\na/1.jpg a/0.jpg\n")  # reversed duplicate dropped
    assert read_pairs(path) == [("a/0.jpg", "a/1.jpg")]

    bad = tmp_path / "bad.txt"
    bad.write_text("a/0.jpg a/1.jpg\n\na/0.jpg a/1.jpg a/2.jpg\n")
    with pytest.raises(FormatError, match=r"bad\.txt:3: expected 'name0 name1', got 3 fields") as e:
        read_pairs(bad)
    assert e.value.line == 3
    bad.write_text("a/0.jpg\n")
    with pytest.raises(FormatError, match=r"bad\.txt:1: "):
        read_pairs(bad)
    bad.write_text("a/0.jpg a/1.jpg\na/2.jpg a/2.jpg\n")
    with pytest.raises(FormatError, match=r"bad\.txt:2: image paired with itself"):
        read_pairs(bad)
    with pytest.raises(FormatError, match=r"bad\.txt:1: unknown image 'a/1.jpg'"):
        read_pairs(bad, known_names={"a/0.jpg", "a/2.jpg"})
    with pytest.raises(FuseLocError, match="not found"):
        read_pairs(tmp_path / "missing.txt")
    with pytest.raises(FuseLocError, match="whitespace"):
        write_pairs([("a b.jpg", "c.jpg")], tmp_path / "x.txt")


def test_pair_match_file_round_trip_and_errors(tmp_path):
    """The geometry job's per-shard file: rows back as written (int64), its key, torn files refused."""
    rows = [("a/0.jpg", "a/1.jpg", np.array([[0, 5], [3, 1], [7, 7]]), np.array([[0, 5], [7, 7]])),
            ("a/0.jpg", "b/2.jpg", np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64))]
    path = write_pair_matches(tmp_path / "shard-000000.npz", rows, key="k1")
    back, key = read_pair_matches(path)
    assert key == "k1" and [(a, b) for a, b, *_ in back] == [(a, b) for a, b, *_ in rows]
    for (*_, m, i), (*_, m2, i2) in zip(rows, back):
        assert m2.dtype == np.int64 and i2.dtype == np.int64
        np.testing.assert_array_equal(m2, m.reshape(-1, 2))
        np.testing.assert_array_equal(i2, i.reshape(-1, 2))
    assert [p.name for p in tmp_path.iterdir()] == ["shard-000000.npz"]  # no temporary left behind
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(FormatError, match="unreadable pair-match file"):
        read_pair_matches(path)
    np.savez(path, names0=np.array(["a"]), names1=np.array(["b"]), match_offsets=np.array([0, 3]),
             inlier_offsets=np.array([0, 0]), matches=np.zeros((2, 2), np.int32), inliers=np.zeros((0, 2), np.int32),
             key=np.asarray(""))
    with pytest.raises(FormatError, match="rows and offsets disagree"):
        read_pair_matches(path)
