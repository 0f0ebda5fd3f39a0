"""Benchmark dataset adapters (storage/datasets/), result files (storage/submission.py) and
`fuseloc dataset check|prepare`, `fuseloc submission ...`.

Every fixture is a tiny download in the benchmark's own layout and file formats (COLMAP
binary/text written by pycolmap, NVM text, the list files), built from known cameras and 3D
points, with real pixels: downscaled copies of a Strecha photograph. The adapters' cameras
must project each 3D point onto its stored 2D measurement (within 1 px)."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from PIL import Image
from test_nvm import max_reprojection_error

from fuseloc.core.errors import FormatError, FuseLocError
from fuseloc.core.geometry import camera_center, pose_error, project, rigid
from fuseloc.jobs.cli import main as cli
from fuseloc.pipeline.cambridge_table import evaluate_cambridge, format_cambridge_table
from fuseloc.storage.colmap import add_posed_image, read_model, write_model
from fuseloc.storage.datasets import DatasetCheckError, check_dataset, prepare_dataset
from fuseloc.storage.datasets.cambridge import HLOC_FOLDER
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.nvm import NVMCamera, NVMModel, to_centered, write_nvm
from fuseloc.storage.poses import read_poses, write_poses
from fuseloc.storage.queries import read_query_list
from fuseloc.storage.submission import (
    merge_cmu_slices,
    submission_path,
    write_submission,
)


# ---------------------------------------------------------------- fixture building blocks
@pytest.fixture(scope="session")
def photo(strecha_image) -> Image.Image:
    """A real photograph, downscaled once (draft mode keeps this fast)."""
    with Image.open(strecha_image) as im:
        im.draft("RGB", (384, 256))
        return im.convert("RGB").resize((192, 128))


def save_image(photo: Image.Image, path, size) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    photo.resize(size).save(path)


def make_scene(n_images: int, n_points: int = 24, seed: int = 0):
    """(poses [cam_from_world], points [P x 3]): cameras on a short line looking at +z."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-1.2, -0.7, 5], [1.2, 0.7, 8], (n_points, 3))
    poses = []
    for k in range(n_images):
        a = np.radians(4.0 * (k - n_images / 2))
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        poses.append(rigid(R, -R @ np.array([0.3 * k - 0.5, 0.05 * k, 0.1 * k])))
    return poses, xyz


def make_colmap(names, cameras, poses, xyz, observe=None, keypoint_scale=1.0) -> pycolmap.Reconstruction:
    """A COLMAP model of known poses; image k observes points `observe(k)` (default all) at
    their exact projections times `keypoint_scale` (None: no points at all)."""
    rec = pycolmap.Reconstruction()
    tracks = {p: [] for p in range(len(xyz))}
    for k, (name, camera, pose) in enumerate(zip(names, cameras, poses)):
        seen = [] if observe is None and keypoint_scale is None else list(observe(k) if observe else range(len(xyz)))
        pix, _ = project(camera, pose, xyz[seen]) if seen else (np.zeros((0, 2)), None)
        image_id = add_posed_image(rec, name, camera, pose, pix * (keypoint_scale or 1.0))
        for slot, p in enumerate(seen):
            tracks[p].append((image_id, slot))
    for p, elements in tracks.items():
        if len(elements) >= 2:
            track = pycolmap.Track()
            for image_id, slot in elements:
                track.add_element(image_id, slot)
            point = pycolmap.Point3D()
            point.xyz, point.track = xyz[p], track
            rec.add_point3D_with_id(p + 1, point)
    return rec


def make_nvm_model(names, focal, poses, xyz, size, observe=None) -> NVMModel:
    """NVM model of known poses: measurements are the projections relative to the image centre."""
    W, H = size
    cameras, point, image, feature, xy = [], [], [], [], []
    for k, (name, pose) in enumerate(zip(names, poses)):
        cam = NVMCamera.from_pose(name, focal, pose)
        cameras.append(cam)
        camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=W, height=H, params=[focal, W / 2, H / 2])
        seen = list(observe(k) if observe else range(len(xyz)))
        pix, _ = project(camera, pose, xyz[seen])
        for slot, p in enumerate(seen):
            point.append(p), image.append(k), feature.append(slot), xy.append(to_centered(pix[slot:slot + 1], W, H)[0])
    return NVMModel(tuple(cameras), xyz, np.full((len(xyz), 3), 128, np.uint8), np.array(point), np.array(image),
                    np.array(feature), np.array(xy).reshape(-1, 2))


def write_cambridge_poses(path, names, poses) -> None:
    """dataset_train/test.txt: 3 header lines, then `name X Y Z W P Q R` (centre, world-to-camera q)."""
    lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
    for name, pose in zip(names, poses):
        qx, qy, qz, qw = pose.rotation.quat
        lines.append(" ".join([name, *(repr(float(v)) for v in (*camera_center(pose), qw, qx, qy, qz))]))
    path.write_text("\n".join(lines) + "\n")


def prepared_model(manifest_path) -> pycolmap.Reconstruction:
    return read_model(load_manifest(manifest_path).check().resolve().model)


# ---------------------------------------------------------------- Cambridge
@pytest.mark.parametrize("keypoint_scale", [1.0, 2.0], ids=["keypoints-at-1024px", "keypoints-full-size"])
def test_cambridge_hloc_models_are_rescaled_to_the_images(tmp_path, photo, keypoint_scale):
    root, scene = tmp_path / "cambridge", "ShopFacade"
    names = [f"seq1/frame{k:05d}.png" for k in range(5)]
    for n in names:
        save_image(photo, root / scene / n, (128, 72))
    poses, xyz = make_scene(5)
    small = pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=36, params=[50.0, 32.0, 18.0, 0.02])
    hloc = root / HLOC_FOLDER / scene
    # model_train: images at 1024 px in the real data (here 64 px), keypoints at model or full scale
    write_model(make_colmap(names[:3], [small] * 3, poses[:3], xyz, keypoint_scale=keypoint_scale), hloc / "model_train")
    write_model(make_colmap(names, [small] * 5, poses, xyz, keypoint_scale=None), hloc / "empty_all", text=True)
    (hloc / "list_query.txt").write_text("\n".join(names[3:]) + "\n")
    write_cambridge_poses(root / scene / "dataset_test.txt", names[3:], poses[3:])

    report = check_dataset("cambridge", root)
    assert report.ok, report.problems
    assert report.counts["ShopFacade queries"] == 2 and report.counts["ShopFacade map images"] == 3
    assert any("median difference 0.000 m / 0.000 deg" in n for n in report.notes)

    [manifest] = prepare_dataset("cambridge", root, tmp_path / "out")
    rec = prepared_model(manifest)
    assert {(c.width, c.height) for c in rec.cameras.values()} == {(128, 72)}
    np.testing.assert_allclose(rec.cameras[1].params, [100.0, 64.0, 36.0, 0.02])
    assert max_reprojection_error(rec) < 1.0
    m = load_manifest(manifest).resolve()
    queries = read_query_list(m.queries)
    assert [q.name for q in queries] == names[3:]
    np.testing.assert_allclose(queries[0].camera.params, [100.0, 64.0, 36.0, 0.02])
    assert queries[0].camera.width == 128
    gt = read_poses(m.ground_truth)
    for n, pose in zip(names[3:], poses[3:]):
        assert pose_error(gt[n], pose)[0] < 1e-9
    assert (m.images / names[0]).is_file()


def test_cambridge_as_distributed_uses_the_nvm(tmp_path, photo):
    root, scene = tmp_path / "cambridge", "KingsCollege"
    names = [f"seq1/frame{k:05d}.png" for k in range(5)]
    for n in names:
        save_image(photo, root / scene / n, (96, 64))
    poses, xyz = make_scene(5, n_points=30)
    # the NVM names the frames .jpg (as the real one does); points 0-5 are seen by test images only
    observe = lambda k: range(6, 30) if k < 3 else range(0, 30)  # noqa: E731
    nvm = make_nvm_model([n.replace(".png", ".jpg") for n in names], 80.0, poses, xyz, (96, 64), observe)
    write_nvm(nvm, root / scene / "reconstruction.nvm")
    write_cambridge_poses(root / scene / "dataset_train.txt", names[:3], poses[:3])
    write_cambridge_poses(root / scene / "dataset_test.txt", names[3:], poses[3:])

    report = check_dataset("cambridge", root)
    assert report.ok, report.problems
    [manifest] = prepare_dataset("cambridge", root, tmp_path / "out")
    rec = prepared_model(manifest)
    assert sorted(im.name for im in rec.images.values()) == names[:3]
    assert rec.num_points3D() == 24  # what only the queries saw is not in the map
    assert max_reprojection_error(rec) < 1e-6
    m = load_manifest(manifest).resolve()
    gt = read_poses(m.ground_truth)
    for n, pose in zip(names[3:], poses[3:]):
        t, r = pose_error(gt[n], pose)
        assert t < 1e-9 and r < 1e-6
    q = read_query_list(m.queries)[0]
    assert q.camera.model.name == "SIMPLE_RADIAL" and list(q.camera.params[:3]) == [80.0, 48.0, 32.0]


def test_cambridge_check_lists_what_is_missing(tmp_path, photo):
    root = tmp_path / "cambridge"
    (root / "GreatCourt").mkdir(parents=True)
    report = check_dataset("cambridge", root)
    text = "\n".join(report.problems)
    assert "dataset_train.txt" in text and "dataset_test.txt" in text and "reconstruction.nvm" in text
    with pytest.raises(DatasetCheckError, match="3 problem"):
        prepare_dataset("cambridge", root, tmp_path / "out")


# ---------------------------------------------------------------- Aachen
def make_aachen(root, photo):
    db = [f"db/{k}.jpg" for k in range(1, 4)]
    for n in db + ["query/day/milestone/q1.jpg", "query/night/nexus5x/q2.jpg"]:
        save_image(photo, root / "images_upright" / n, (96, 64))
    poses, xyz = make_scene(3)
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=96, height=64, params=[90.0, 48.0, 32.0, -0.01])
    write_model(make_colmap(db, [cam] * 3, poses, xyz), root / "3D-models" / "aachen_v_1_1", text=True)
    (root / "queries").mkdir()
    (root / "queries" / "day_time_queries_with_intrinsics.txt").write_text(
        "query/day/milestone/q1.jpg SIMPLE_RADIAL 96 64 88.0 48.0 32.0 0.01\n")
    (root / "queries" / "night_time_queries_with_intrinsics.txt").write_text(
        "query/night/nexus5x/q2.jpg SIMPLE_RADIAL 96 64 87.0 48.5 32.5 0.0\n")


def test_aachen_prepare_references_the_model(tmp_path, photo):
    root = tmp_path / "aachen"
    make_aachen(root, photo)
    report = check_dataset("aachen", root)
    assert report.ok, report.problems
    assert report.counts["map images"] == 3 and report.counts["night_time_queries"] == 1
    [manifest] = prepare_dataset("aachen", root, tmp_path / "out")
    m = load_manifest(manifest).resolve()
    assert m.model == (root / "3D-models" / "aachen_v_1_1").resolve() and m.ground_truth is None
    assert [q.name for q in read_query_list(m.queries)] == ["query/day/milestone/q1.jpg", "query/night/nexus5x/q2.jpg"]
    assert max_reprojection_error(prepared_model(manifest)) < 1e-6


def test_aachen_query_without_intrinsics_names_file_and_line(tmp_path, photo, capsys):
    root = tmp_path / "aachen"
    make_aachen(root, photo)
    night = root / "queries" / "night_time_queries_with_intrinsics.txt"
    night.write_text(night.read_text() + "query/night/nexus5x/q3.jpg SIMPLE_RADIAL 96 64\n")
    (root / "images_upright" / "db" / "2.jpg").unlink()
    assert cli(["dataset", "check", "aachen", str(root)]) == 2
    err = capsys.readouterr().err
    assert f"{night}:2: camera model SIMPLE_RADIAL takes 4 params, got 0" in err
    assert "1 map images missing" in err and "db/2.jpg" in err


# ---------------------------------------------------------------- RobotCar
def make_robotcar(root, photo):
    images = root / "images"
    ref = [f"overcast-reference/rear/{t}.jpg" for t in (100, 101, 102)]
    queries = ["night/rear/200.jpg", "dawn/left/300.jpg", "sun/rear/400.jpg"]
    for n in ref + queries:
        save_image(photo, images / n, (64, 64))
    poses, xyz = make_scene(3)
    # the NVM says ./overcast-reference/rear/100.png for the file .../100.jpg
    nvm = make_nvm_model([f"./{n[:-4]}.png" for n in ref], 40.0, poses, xyz, (64, 64))
    write_nvm(nvm, root / "3D-models" / "all-merged" / "all.nvm")
    (root / "intrinsics").mkdir()
    for cam, cx in (("left", 30.1), ("rear", 31.2), ("right", 32.3)):
        (root / "intrinsics" / f"{cam}_intrinsics.txt").write_text(f"fx 40.000000\nfy 40.000000\ncx {cx}\ncy 30.5\n")
    (root / "robotcar_v2_test.txt").write_text("rear/200.png\nleft/300.jpg\n")
    return nvm


def test_robotcar_nvm_centre_convention_and_query_names(tmp_path, photo):
    root = tmp_path / "robotcar"
    nvm = make_robotcar(root, photo)
    report = check_dataset("robotcar", root)
    assert report.ok, report.problems
    assert report.counts["queries"] == 2
    [manifest] = prepare_dataset("robotcar", root, tmp_path / "out")
    rec = prepared_model(manifest)
    image = rec.find_image_with_name("overcast-reference/rear/100.jpg")
    assert image is not None and rec.num_images() == 3
    got = np.array([p.xy for p in image.points2D])
    np.testing.assert_allclose(got, nvm.xy[nvm.image == 0] + 32.0)  # centre of a 64 x 64 image
    assert max_reprojection_error(rec) < 1e-6
    queries = read_query_list(load_manifest(manifest).resolve().queries)
    assert [q.name for q in queries] == ["night/rear/200.jpg", "dawn/left/300.jpg"]
    assert queries[1].camera.model.name == "PINHOLE" and list(queries[1].camera.params) == [40.0, 40.0, 30.1, 30.5]


def test_robotcar_check_reports_missing_intrinsics_and_bad_nvm(tmp_path, photo):
    root = tmp_path / "robotcar"
    make_robotcar(root, photo)
    (root / "intrinsics" / "left_intrinsics.txt").unlink()
    nvm = root / "3D-models" / "all-merged" / "all.nvm"
    nvm.write_text(nvm.read_text().replace("\n3\n", "\n3 cameras\n", 1))
    report = check_dataset("robotcar", root)
    text = "\n".join(report.problems)
    assert "left_intrinsics.txt (intrinsics of the left camera)" in text
    assert f"{nvm}:3: bad camera count line" in text


# ---------------------------------------------------------------- CMU
CMU_INTRINSICS = ("c0 OPENCV 80 60 70.0 71.0 40.0 30.0 -0.05 0.01 0.0001 0.0002\n"
                  "c1 OPENCV 80 60 72.0 72.5 39.0 31.0 -0.04 0.01 0.0 0.0\n")


def make_cmu(root, photo):
    root.mkdir(parents=True)
    (root / "intrinsics.txt").write_text("# camera model width height params\n" + CMU_INTRINSICS)
    cam = pycolmap.Camera(model="OPENCV", width=80, height=60, params=[70.0, 71.0, 40.0, 30.0, -0.05, 0.01, 0.0001, 0.0002])
    for i, kind in ((2, "colmap"), (3, "nvm")):
        s = root / f"slice{i}"
        db = [f"img_{k:05d}_c0_{1000 + k}us.jpg" for k in range(3)]
        for n in db:
            save_image(photo, s / "database" / n, (80, 60))
        save_image(photo, s / "query" / f"img_00100_c1_{i}00us.jpg", (80, 60))
        (s / f"test-images-{i}.txt").write_text(f"img_00100_c1_{i}00us.jpg\n")
        poses, xyz = make_scene(3, seed=i)
        if kind == "colmap":
            write_model(make_colmap(db, [cam] * 3, poses, xyz), s / "sparse")
        else:
            write_nvm(make_nvm_model(db, 70.0, poses, xyz, (80, 60)), s / "sparse" / f"slice{i}.nvm")


def test_cmu_slices_colmap_and_nvm(tmp_path, photo):
    root = tmp_path / "cmu"
    make_cmu(root, photo)
    report = check_dataset("cmu", root)
    assert report.ok, report.problems
    assert report.counts == {"slice2 map images": 3, "slice2 queries": 1, "slice3 map images": 3, "slice3 queries": 1}
    manifests = prepare_dataset("cmu", root, tmp_path / "out")
    assert [p.parent.name for p in manifests] == ["slice2", "slice3"]
    for i, manifest in zip((2, 3), manifests):
        m = load_manifest(manifest).resolve()
        rec = read_model(m.model)
        assert sorted(im.name for im in rec.images.values()) == [f"database/img_{k:05d}_c0_{1000 + k}us.jpg" for k in range(3)]
        assert all((m.images / im.name).is_file() for im in rec.images.values())
        assert max_reprojection_error(rec) < 1e-6
        [q] = read_query_list(m.queries)
        assert q.name == f"query/img_00100_c1_{i}00us.jpg" and (m.images / q.name).is_file()
        assert q.camera.model.name == "OPENCV" and q.camera.params[0] == 72.0


def test_cmu_query_of_a_camera_without_intrinsics(tmp_path, photo):
    root = tmp_path / "cmu"
    make_cmu(root, photo)
    listing = root / "slice2" / "test-images-2.txt"
    listing.write_text(listing.read_text() + "img_00101_c2_900us.jpg\n")
    with pytest.raises(DatasetCheckError) as err:
        prepare_dataset("cmu", root, tmp_path / "out", slices=[2])
    assert f"{listing}:2: query 'img_00101_c2_900us.jpg': camera 'c2' has no intrinsics" in str(err.value)
    (root / "slice3" / "sparse" / "slice3.nvm").unlink()
    report = check_dataset("cmu", root, slices=[3])
    assert any("no map model" in p for p in report.problems)


# ---------------------------------------------------------------- submissions
def _pose(k: float) -> pycolmap.Rigid3d:
    a = np.radians(k)
    return rigid(np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]), [k, 2 * k, -k])


def test_result_files_line_by_line(tmp_path):
    p = write_submission("robotcar", {"night/rear/1417176458999821.jpg": _pose(1), "dawn/left/2.jpg": None},
                         submission_path("robotcar", tmp_path, "fuseloc-light"))
    assert p.name == "RobotCar-Seasons-v2_fuseloc-light.txt"
    [line] = p.read_text().splitlines()
    fields = line.split()
    assert fields[0] == "rear/1417176458999821.jpg" and len(fields) == 8
    qx, qy, qz, qw = _pose(1).rotation.quat
    np.testing.assert_allclose([float(v) for v in fields[1:]], [qw, qx, qy, qz, *_pose(1).translation], rtol=0, atol=0)

    p = write_submission("aachen", {"query/night/nexus5x/IMG_2.jpg": _pose(2), "query/day/milestone/a.jpg": _pose(3)},
                         tmp_path / "aachen.txt")
    assert [ln.split()[0] for ln in p.read_text().splitlines()] == ["IMG_2.jpg", "a.jpg"]
    with pytest.raises(FormatError, match="both become 'x.jpg'"):
        write_submission("aachen", {"query/day/a/x.jpg": _pose(1), "query/night/b/x.jpg": _pose(2)}, tmp_path / "bad.txt")

    s2 = write_poses({"query/img_00001_c0_1us.jpg": _pose(1)}, tmp_path / "s2.txt")
    s3 = write_poses({"query/img_00002_c1_2us.jpg": _pose(2), "query/img_00003_c1_3us.jpg": _pose(3)}, tmp_path / "s3.txt")
    merged = merge_cmu_slices([s2, s3], tmp_path / "cmu.txt").read_text().splitlines()
    assert [ln.split()[0] for ln in merged] == ["img_00001_c0_1us.jpg", "img_00002_c1_2us.jpg", "img_00003_c1_3us.jpg"]
    assert merged[0].split()[1:] == s2.read_text().split()[1:]
    with pytest.raises(FormatError, match="also in"):
        merge_cmu_slices([s2, s2], tmp_path / "cmu.txt")


def _perturbed(pose: pycolmap.Rigid3d, metres: float, degrees: float) -> pycolmap.Rigid3d:
    """`pose` with its centre moved by `metres` along x and its rotation turned by `degrees`."""
    a = np.radians(degrees)
    dR = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    R = dR @ pose.rotation.matrix()
    return rigid(R, -R @ (camera_center(pose) + [metres, 0, 0]))


def test_cambridge_table_counts_failures(tmp_path):
    gt = {"ShopFacade": {f"q{k}": _pose(k) for k in range(3)}, "KingsCollege": {f"q{k}": _pose(k) for k in range(3)}}
    est = {"ShopFacade": {f"q{k}": _perturbed(_pose(k), 0.1 * (k + 1), 1.0 * (k + 1)) for k in range(3)},
           "KingsCollege": {"q0": _perturbed(_pose(0), 0.05, 0.5), "q1": _perturbed(_pose(1), 0.1, 1.0), "q2": None}}
    evals = evaluate_cambridge(est, gt)
    assert evals["KingsCollege"].num_localized == 2
    table = format_cambridge_table({"fuseloc-light": evals}).splitlines()
    assert table[0].split()[:3] == ["method", "King's", "Shop"]
    # medians over all queries (the failure is infinite): King's 10 cm / 1 deg, Shop 20 cm / 2 deg
    assert table[2].split() == ["fuseloc-light", "10.0/1.00", "20.0/2.00", "15.0/1.50"]
    with pytest.raises(FuseLocError, match="differ"):
        evaluate_cambridge({"ShopFacade": est["ShopFacade"]}, gt)


def test_cli_prepare_and_submission(tmp_path, photo, capsys):
    root = tmp_path / "aachen"
    make_aachen(root, photo)
    assert cli(["dataset", "check", "aachen", str(root)]) == 0
    assert "aachen at" in capsys.readouterr().out
    assert cli(["dataset", "prepare", "aachen", str(root), "--out", str(tmp_path / "out")]) == 0
    assert capsys.readouterr().out.strip().endswith("dataset.json")
    assert cli(["dataset", "check", "aachen", str(tmp_path / "nowhere")]) == 2
    assert "missing folder" in capsys.readouterr().err
    assert cli(["dataset", "check", "aachen", str(root), "--slices", "2"]) == 2
    results = write_poses({"query/night/nexus5x/q2.jpg": _pose(1)}, tmp_path / "results.txt")
    assert cli(["submission", "write", "aachen", str(results), "--method", "light", "--out", str(tmp_path / "sub")]) == 0
    written = tmp_path / "sub" / "Aachen-v1.1_light.txt"
    assert capsys.readouterr().out.strip() == str(written)
    assert written.read_text().split()[0] == "q2.jpg"
