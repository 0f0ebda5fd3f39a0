"""On-disk formats: COLMAP models, hloc query lists, benchmark pose lists, dataset manifests.
Real pycolmap objects and files throughout; every reader is checked on its own writer's output
and on hand-written files, and bad input must raise FormatError naming file and line."""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import FormatError
from fuseloc.core.geometry import project, rigid
from fuseloc.storage.colmap import (
    ModelError,
    add_posed_image,
    model_stats,
    read_model,
    write_model,
)
from fuseloc.storage.manifest import DatasetManifest, load_manifest, save_manifest
from fuseloc.storage.poses import read_poses, write_poses
from fuseloc.storage.queries import (
    QueryEntry,
    camera_model_param_counts,
    read_query_list,
    write_query_list,
)


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _model_with_points():
    """Three posed images, two cameras, four 3D points with tracks; observations are exact
    projections except point 0 in image 2, moved by (3, 4) px (a 5 px residual)."""
    rec = pycolmap.Reconstruction()
    cam_a = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500.0, 510.0, 320.5, 240.25])
    cam_b = pycolmap.Camera(model="SIMPLE_RADIAL", width=800, height=600, params=[700.0, 400.0, 300.0, -0.01])
    poses = [rigid(_rot([0, 1, 0], 0), [0, 0, 0]), rigid(_rot([0, 1, 0], -5), [-0.5, 0, 0]),
             rigid(_rot([1, 1, 0], 4), [0.3, -0.2, 0.1])]
    cams = [cam_a, cam_a, cam_b]
    X = np.array([[0.0, 0.0, 5.0], [0.5, -0.3, 6.0], [-0.4, 0.2, 4.0], [0.1, 0.4, 7.0]])
    ids = []
    for k, (cam, pose) in enumerate(zip(cams, poses)):
        pix, depth = project(cam, pose, X)
        assert np.all(depth > 0)
        if k == 1:
            pix[0] += [3.0, 4.0]
        ids.append(add_posed_image(rec, f"seq/img_{k}.jpg", cam, pose, keypoints=pix))
    for p in range(len(X)):
        track = pycolmap.Track()
        for image_id in ids:
            track.add_element(image_id, p)
        rec.add_point3D(X[p], track, np.array([10 * p, 20, 30], dtype=np.uint8))
    return rec


def _assert_same_model(a: pycolmap.Reconstruction, b: pycolmap.Reconstruction):
    assert sorted(a.cameras) == sorted(b.cameras)
    for cid, cam in a.cameras.items():
        other = b.cameras[cid]
        assert (cam.model, cam.width, cam.height) == (other.model, other.width, other.height)
        np.testing.assert_allclose(cam.params, other.params, rtol=0, atol=1e-12)
    assert {i.name for i in a.images.values()} == {i.name for i in b.images.values()}
    for iid, img in a.images.items():
        other = b.images[iid]
        assert other.name == img.name and other.camera_id == img.camera_id
        np.testing.assert_allclose(other.cam_from_world().matrix(), img.cam_from_world().matrix(), atol=1e-12)
        np.testing.assert_allclose([p.xy for p in other.points2D], [p.xy for p in img.points2D], atol=1e-9)
        assert [p.point3D_id for p in other.points2D] == [p.point3D_id for p in img.points2D]
    assert sorted(a.points3D) == sorted(b.points3D)
    for pid, pt in a.points3D.items():
        other = b.points3D[pid]
        np.testing.assert_allclose(other.xyz, pt.xyz, atol=1e-12)
        assert other.color.tolist() == pt.color.tolist()
        assert sorted((e.image_id, e.point2D_idx) for e in other.track.elements) == \
            sorted((e.image_id, e.point2D_idx) for e in pt.track.elements)


@pytest.mark.parametrize("text", [False, True])
def test_colmap_round_trip_with_points_and_tracks(tmp_path, text):
    rec = _model_with_points()
    out = write_model(rec, tmp_path / "model", text=text)
    ext = "txt" if text else "bin"
    assert out == tmp_path / "model"
    assert {"cameras", "images", "points3D", "frames", "rigs"} <= {p.stem for p in out.glob(f"*.{ext}")}
    back = read_model(out)
    _assert_same_model(rec, back)
    stats = model_stats(back)
    assert stats["cameras"] == 2 and stats["images"] == stats["registered_images"] == 3
    assert stats["points"] == 4 and stats["observations"] == 12
    assert stats["mean_track_length"] == pytest.approx(3.0)
    # point 0: residuals (0, 5, 0) -> 5/3 px; the other points are exact; mean over points
    assert stats["mean_reprojection_error_px"] == pytest.approx(5 / 3 / 4, abs=1e-6)


def test_write_model_replaces_other_format(tmp_path):
    rec = _model_with_points()
    write_model(rec, tmp_path / "m", text=False)
    single = pycolmap.Reconstruction(rec)
    single.delete_point3D(1)
    write_model(single, tmp_path / "m", text=True)
    assert not list((tmp_path / "m").glob("*.bin"))  # a stale binary model would win on reading
    assert read_model(tmp_path / "m").num_points3D() == 3


def test_add_posed_image_reuses_identical_camera_and_rejects_duplicates():
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=100, height=80, params=[90.0, 90.0, 50.0, 40.0])
    a = add_posed_image(rec, "a.jpg", cam, pycolmap.Rigid3d())
    b = add_posed_image(rec, "b.jpg", pycolmap.Camera(model="PINHOLE", width=100, height=80,
                                                      params=[90.0, 90.0, 50.0, 40.0]), pycolmap.Rigid3d())
    c = add_posed_image(rec, "c.jpg", pycolmap.Camera(model="PINHOLE", width=100, height=80,
                                                      params=[90.0, 90.0, 50.5, 40.0]), pycolmap.Rigid3d())
    assert rec.images[a].camera_id == rec.images[b].camera_id != rec.images[c].camera_id
    assert rec.num_cameras() == 2 and rec.num_rigs() == 2 and rec.num_reg_images() == 3
    with pytest.raises(ModelError, match="a.jpg"):
        add_posed_image(rec, "a.jpg", cam, pycolmap.Rigid3d())


def test_read_model_errors_name_folder_and_file(tmp_path):
    with pytest.raises(FormatError, match="no such folder") as e:
        read_model(tmp_path / "nope")
    assert e.value.path == tmp_path / "nope"
    write_model(_model_with_points(), tmp_path / "m")
    (tmp_path / "m" / "points3D.bin").unlink()
    with pytest.raises(FormatError, match=r"missing points3D\.bin"):
        read_model(tmp_path / "m")
    write_model(_model_with_points(), tmp_path / "c")
    images = tmp_path / "c" / "images.bin"
    images.write_bytes(images.read_bytes()[:37])  # truncated mid-record
    with pytest.raises(FormatError, match=r"corrupt COLMAP bin model") as e:
        read_model(tmp_path / "c")
    assert str(tmp_path / "c") in str(e.value)


# ---------------------------------------------------------------- query lists

QUERY_CAMERAS = [
    ("q/simple.jpg", "SIMPLE_PINHOLE", 640, 480, [500.0, 320.0, 240.0]),
    ("q/pinhole.jpg", "PINHOLE", 3072, 2048, [2759.48, 2764.16, 1521.19, 1007.31]),
    ("q/radial.jpg", "SIMPLE_RADIAL", 1600, 1200, [1469.2, 800.0, 600.0, -0.0353]),
    ("q/opencv.jpg", "OPENCV", 1024, 768, [800.1, 801.2, 512.3, 384.4, -0.1, 0.01, 1e-4, -2e-4]),
    ("q/fisheye.jpg", "OPENCV_FISHEYE", 1280, 1024, [400.0, 401.0, 640.0, 512.0, 0.1, -0.02, 0.003, -1e-4]),
]


def test_query_list_round_trip_several_models(tmp_path):
    entries = [QueryEntry(n, pycolmap.Camera(model=m, width=w, height=h, params=p)) for n, m, w, h, p in QUERY_CAMERAS]
    path = write_query_list(entries, tmp_path / "queries.txt")
    back = read_query_list(path)
    assert [e.name for e in back] == [e.name for e in entries]
    for a, b in zip(entries, back):
        assert (a.camera.model, a.camera.width, a.camera.height) == (b.camera.model, b.camera.width, b.camera.height)
        assert list(a.camera.params) == list(b.camera.params)  # full precision: exact


def test_query_list_hand_written_with_comments(tmp_path):
    path = tmp_path / "q.txt"
    path.write_text("# hloc query list\n\nday/a.jpg SIMPLE_RADIAL 1600 1200 1469.2 800 600 -0.0353\n"
                    "  # indented comment\nnight/b.jpg PINHOLE 10 20 1 2 3 4\n")
    entries = read_query_list(path)
    assert [e.name for e in entries] == ["day/a.jpg", "night/b.jpg"]
    assert entries[0].camera.model == pycolmap.CameraModelId.SIMPLE_RADIAL
    assert list(entries[0].camera.params) == [1469.2, 800.0, 600.0, -0.0353]
    assert (entries[1].camera.width, entries[1].camera.height) == (10, 20)


def test_param_counts_follow_colmap():
    counts = camera_model_param_counts()
    assert counts["SIMPLE_PINHOLE"] == 3 and counts["PINHOLE"] == 4 and counts["SIMPLE_RADIAL"] == 4
    assert counts["RADIAL"] == 5 and counts["OPENCV"] == 8 and counts["FULL_OPENCV"] == 12
    assert "INVALID" not in counts


@pytest.mark.parametrize("line, message", [
    ("a.jpg PINHOLE 640", "expected 'name MODEL WIDTH HEIGHT"),
    ("a.jpg PINHOL 640 480 1 2 3 4", "unknown camera model 'PINHOL'"),
    ("a.jpg PINHOLE 640 480 1 2 3", "PINHOLE takes 4 params, got 3"),
    ("a.jpg SIMPLE_PINHOLE 640 480 1 2 3 4", "SIMPLE_PINHOLE takes 3 params, got 4"),
    ("a.jpg PINHOLE 640 480 1 2 x 4", "'x' is not a number"),
    ("a.jpg PINHOLE 640 480 1 2 nan 4", "'nan' is not finite"),
    ("a.jpg PINHOLE 0 480 1 2 3 4", "WIDTH: 0 is not positive"),
    ("a.jpg PINHOLE 640.5 480 1 2 3 4", "WIDTH: '640.5' is not an integer"),
    ("b.jpg PINHOLE 640 480 1 2 3 4", "already listed on line 2"),
])
def test_query_list_errors_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "queries.txt"
    path.write_text(f"# header\nb.jpg PINHOLE 640 480 1 2 3 4\n\n{line}\n")
    with pytest.raises(FormatError) as e:
        read_query_list(path)
    assert e.value.path == path and e.value.line == 4
    assert str(e.value).startswith(f"{path}:4: ") and message in str(e.value)


def test_query_list_missing_file(tmp_path):
    with pytest.raises(FormatError, match="no such file") as e:
        read_query_list(tmp_path / "missing.txt")
    assert e.value.path == tmp_path / "missing.txt"


# ---------------------------------------------------------------- pose lists

def test_pose_file_order_is_w_x_y_z(tmp_path):
    # 90 deg about z: q = (w, x, y, z) = (cos 45, 0, 0, sin 45); pycolmap stores (x, y, z, w)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    path = write_poses({"z90.jpg": rigid(Rz, [1.0, 2.0, 3.0])}, tmp_path / "p.txt")
    fields = path.read_text().split()
    assert fields[0] == "z90.jpg"
    np.testing.assert_allclose([float(v) for v in fields[1:]], [np.sqrt(0.5), 0, 0, np.sqrt(0.5), 1, 2, 3], atol=1e-15)
    # and a hand-written line in file order reads back as that rotation, not a permuted one
    (tmp_path / "h.txt").write_text("z90.jpg 0.7071067811865476 0 0 0.7071067811865476 1 2 3\n"
                                    "x90.jpg 0.7071067811865476 0.7071067811865476 0 0 0 0 0\n")
    poses = read_poses(tmp_path / "h.txt")
    np.testing.assert_allclose(poses["z90.jpg"].rotation.matrix(), Rz, atol=1e-12)
    np.testing.assert_allclose(poses["z90.jpg"].translation, [1, 2, 3])
    np.testing.assert_allclose(poses["x90.jpg"].rotation.matrix(), _rot([1, 0, 0], 90), atol=1e-12)


def test_pose_round_trip_sorted_full_precision_none_skipped(tmp_path):
    rng = np.random.default_rng(7)
    poses = {}
    for k in range(20):
        q = rng.normal(size=4)
        poses[f"db/{19 - k:03d}.jpg"] = pycolmap.Rigid3d(pycolmap.Rotation3d(q / np.linalg.norm(q)), rng.normal(size=3) * 100)
    poses["db/unlocalized.jpg"] = None
    path = write_poses(poses, tmp_path / "poses.txt")
    lines = path.read_text().splitlines()
    assert len(lines) == 20 and [ln.split()[0] for ln in lines] == sorted(n for n in poses if poses[n] is not None)
    back = read_poses(path)
    assert set(back) == {n for n, p in poses.items() if p is not None}
    for name, pose in back.items():
        assert pose.translation.tolist() == poses[name].translation.tolist()  # exact
        np.testing.assert_allclose(pose.rotation.matrix(), poses[name].rotation.matrix(), atol=1e-15)


def test_pose_reader_accepts_six_digit_quaternions(tmp_path):
    (tmp_path / "p.txt").write_text("a.jpg 0.707107 0 0 0.707107 0 0 0\n")
    q = read_poses(tmp_path / "p.txt")["a.jpg"].rotation.quat
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)  # normalized on reading


@pytest.mark.parametrize("line, message", [
    ("a.jpg 1 0 0 0 1 2", "8 fields), got 7"),
    ("a.jpg 1 0 0 0 1 2 3 4", "8 fields), got 9"),
    ("a.jpg 1 0 0 0 1 nan 3", "'nan' is not finite"),
    ("a.jpg 1 0 0 zero 1 2 3", "'zero' is not a number"),
    ("a.jpg 0.9 0 0 0 1 2 3", "norm 0.9, not 1"),
    ("b.jpg 1 0 0 0 1 2 3", "already has a pose on line 1"),
])
def test_pose_errors_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "poses.txt"
    path.write_text(f"b.jpg 1 0 0 0 0 0 0\n{line}\n")
    with pytest.raises(FormatError) as e:
        read_poses(path)
    assert e.value.line == 2 and str(e.value).startswith(f"{path}:2: ") and message in str(e.value)


# ---------------------------------------------------------------- manifests

def _dataset_folder(tmp_path):
    root = tmp_path / "ds"
    write_model(_model_with_points(), root / "model")
    write_query_list([QueryEntry("q/a.jpg", pycolmap.Camera(model="PINHOLE", width=4, height=3, params=[1.0, 1, 2, 1.5]))],
                     root / "queries.txt")
    write_poses({"q/a.jpg": pycolmap.Rigid3d()}, root / "gt.txt")
    (root / "images" / "q").mkdir(parents=True)
    return root


def test_manifest_round_trip_relative_paths(tmp_path):
    root = _dataset_folder(tmp_path)
    m = DatasetManifest(name="toy", images=root / "images", model=root / "model", queries=root / "queries.txt",
                        ground_truth=root / "gt.txt", world_offsets={"scene-b": (1000.0, 0.0, 0.0)})
    path = save_manifest(m, root)
    assert path == root / "dataset.json"
    doc = json.loads(path.read_text())
    assert doc["images"] == "images" and doc["model"] == "model" and doc["ground_truth"] == "gt.txt"
    loaded = load_manifest(path).check()
    assert loaded.resolve() == m.resolve() and loaded.world_offsets == {"scene-b": (1000.0, 0.0, 0.0)}
    # the dataset folder moves as a whole: its manifest still resolves
    moved = shutil.copytree(root, tmp_path / "elsewhere")
    again = load_manifest(moved).check().resolve()
    assert again.model == moved / "model" and again.queries == moved / "queries.txt"
    assert read_model(again.model).num_points3D() == 4


def test_manifest_optional_parts_and_check_errors(tmp_path):
    root = _dataset_folder(tmp_path)
    path = save_manifest(DatasetManifest(name="map-only", images=root / "images", model=root / "model"), root / "m.json")
    loaded = load_manifest(path).check()
    assert loaded.queries is None and loaded.ground_truth is None and loaded.world_offsets == {}
    path = save_manifest(DatasetManifest(name="broken", images=root / "nope", model=root / "model",
                                         queries=root / "missing.txt"), root / "b.json")
    with pytest.raises(FormatError) as e:
        load_manifest(path).check()
    text = str(e.value)
    assert text.startswith(str(path.resolve())) and "'images'" in text and "'queries'" in text and "missing.txt" in text
    shutil.rmtree(root / "model")
    with pytest.raises(FormatError, match="'model'.*no such folder"):
        load_manifest(root / "m.json").check()


@pytest.mark.parametrize("content, message, line", [
    ('{"format": "fuseloc-dataset",\n "version": 1,\n "name": }', "invalid JSON", 3),
    ('{"format": "fuseloc-dataset", "version": 1, "images": "i", "model": "m"}', "key 'name'", None),
    ('{"format": "fuseloc-dataset", "version": 1, "name": "x", "images": "i"}', "key 'model'", None),
    ('{"format": "fuseloc-dataset", "version": 2, "name": "x", "images": "i", "model": "m"}', "key 'version'", None),
    ('{"format": "fuseloc-dataset", "version": 1, "name": "x", "images": "i", "model": "m", "ground_thruth": "g"}',
     "unknown key(s) 'ground_thruth'", None),
    ('{"format": "fuseloc-dataset", "version": 1, "name": "x", "images": "i", "model": 3}', "key 'model'", None),
])
def test_manifest_load_errors_name_file_and_key(tmp_path, content, message, line):
    path = tmp_path / "dataset.json"
    path.write_text(content)
    with pytest.raises(FormatError) as e:
        load_manifest(path)
    assert e.value.path == path and e.value.line == line and message in str(e.value)
    with pytest.raises(FormatError, match="no such file"):
        load_manifest(tmp_path / "other.json")


def test_model_stats_without_points_is_nan_error():
    rec = pycolmap.Reconstruction()
    add_posed_image(rec, "a.jpg", pycolmap.Camera(model="PINHOLE", width=4, height=3, params=[1.0, 1, 2, 1.5]), pycolmap.Rigid3d())
    stats = model_stats(rec)
    assert stats["points"] == 0 and stats["images"] == 1 and math.isnan(stats["mean_reprojection_error_px"])
