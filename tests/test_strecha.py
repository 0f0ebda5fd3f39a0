"""Strecha import: ground-truth poses and intrinsics must reproduce the raw `.camera` projection
x ~ K R^T (X - C) (plus the documented 0.5 px pixel-convention shift) and the geometry of real
photographs; malformed `.camera` files fail with file and line."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from PIL import Image

from fuseloc.core.errors import FormatError
from fuseloc.core.geometry import project, project_to_so3
from fuseloc.jobs.cli import main as cli_main
from fuseloc.storage.colmap import read_model
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.poses import read_poses
from fuseloc.storage.queries import read_query_list
from fuseloc.storage.strecha import PIXEL_OFFSET, import_strecha, read_strecha_camera

SCENE = "fountain-P11"


@pytest.fixture(scope="module")
def fountain(strecha_root, tmp_path_factory):
    """fountain-P11 imported once: (manifest, model, queries, ground truth)."""
    path = import_strecha(strecha_root / SCENE, tmp_path_factory.mktemp("fountain"))
    m = load_manifest(path).check().resolve()
    return m, read_model(m.model), read_query_list(m.queries), read_poses(m.ground_truth)


def _raw_projection(cam_file, X, orthonormalize=False):
    """x ~ K R^T (X - C) straight from the file's numbers, in COLMAP's pixel convention."""
    cam = read_strecha_camera(cam_file)
    R = project_to_so3(cam.R) if orthonormalize else cam.R
    x = (cam.K @ R.T @ (X - cam.C).T).T
    return x[:, :2] / x[:, 2:] + PIXEL_OFFSET


def _points_in_front(cam_file, n, seed):
    """`[n x 3]` world points on rays through pixels of the camera's image, 3-20 m deep."""
    cam = read_strecha_camera(cam_file)
    rng = np.random.default_rng(seed)
    pix = rng.uniform([0, 0], [cam.width, cam.height], (n, 2))
    rays = np.linalg.inv(cam.K) @ np.c_[pix, np.ones(n)].T
    return (cam.R @ (rays * rng.uniform(3, 20, n))).T + cam.C


def test_split_names_and_manifest(fountain, strecha_root):
    m, rec, queries, gt = fountain
    assert m.images.resolve() == strecha_root.resolve() and m.world_offsets == {}
    db = sorted(img.name for img in rec.images.values())
    assert db == [f"{SCENE}/images/{i:04d}.jpg" for i in range(11) if i % 3 != 1]
    assert [q.name for q in queries] == [f"{SCENE}/images/{i:04d}.jpg" for i in (1, 4, 7, 10)]
    assert sorted(gt) == [q.name for q in queries]
    assert rec.num_points3D() == 0 and rec.num_reg_images() == 7 and rec.num_cameras() == 1
    for name in db + [q.name for q in queries]:
        assert (m.images / name).is_file()
    cam = rec.cameras[1]
    assert cam.model == pycolmap.CameraModelId.PINHOLE and (cam.width, cam.height) == (3072, 2048)
    np.testing.assert_allclose(cam.params, [2759.48, 2764.16, 1520.69 + 0.5, 1006.81 + 0.5], atol=1e-12)


def test_imported_model_projects_like_the_camera_files(fountain, strecha_root):
    _, rec, queries, gt = fountain
    cam_dir = strecha_root / SCENE / "gt_dense_cameras"
    a, b = (rec.find_image_with_name(f"{SCENE}/images/{i:04d}.jpg") for i in (0, 2))
    X = _points_in_front(cam_dir / "0000.jpg.camera", 50, seed=0)
    for image, cam_file in ((a, "0000.jpg.camera"), (b, "0002.jpg.camera")):
        pix, depth = project(image.camera, image.cam_from_world(), X)
        seen = depth > 0
        assert seen.sum() >= 40  # a and b look at the same fountain
        # same formula, same numbers: 1e-6 px once R is made exactly orthonormal, as the import does
        np.testing.assert_allclose(pix[seen], _raw_projection(cam_dir / cam_file, X[seen], orthonormalize=True),
                                   rtol=0, atol=1e-6)
        # the file's R itself is orthonormal only to ~1e-6 (6 printed digits): ~0.01 px at 3072 px
        np.testing.assert_allclose(pix[seen], _raw_projection(cam_dir / cam_file, X[seen]), rtol=0, atol=0.03)
    # queries: camera from the query list, pose from the ground-truth list
    q = queries[1]  # 0004.jpg
    Xq = _points_in_front(cam_dir / "0004.jpg.camera", 50, seed=1)
    pix, _ = project(q.camera, gt[q.name], Xq)
    np.testing.assert_allclose(pix, _raw_projection(cam_dir / "0004.jpg.camera", Xq, orthonormalize=True), rtol=0, atol=1e-6)


def _sift(path, extractor):
    """SIFT at half resolution (exact 2x2 box reduction), keypoints mapped back to full-size
    COLMAP pixels: with the pixel corner at 0, halving is an exact factor 2."""
    with Image.open(path) as im:
        small = np.asarray(im.convert("L").reduce(2))
    keypoints, descriptors = extractor.extract_from_uint8_array(small)
    xy = pycolmap.keypoints_to_matrix(keypoints)[:, :2] * 2.0
    d = np.asarray(descriptors.data, dtype=np.float32)
    return xy, d / np.linalg.norm(d, axis=1, keepdims=True)


def _mutual_ratio_matches(da, db, ratio=0.8):
    sim = da @ db.T
    nn_ab, nn_ba = sim.argmax(1), sim.argmax(0)
    top2 = np.sort(sim, axis=1)[:, -2:]
    dist = np.sqrt(np.maximum(2 - 2 * top2, 0))  # unit vectors: distance from cosine
    keep = (nn_ba[nn_ab] == np.arange(len(da))) & (dist[:, 1] < ratio * dist[:, 0])
    idx = np.flatnonzero(keep)
    return idx, nn_ab[idx]


def _projection_matrix(image):
    K = image.camera.calibration_matrix()
    return K @ image.cam_from_world().matrix()


def _triangulate_dlt(P1, P2, x1, x2):
    """Linear (DLT) triangulation of `[N x 2]` correspondences; returns `[N x 3]`."""
    X = []
    for (u1, v1), (u2, v2) in zip(x1, x2):
        A = np.stack([u1 * P1[2] - P1[0], v1 * P1[2] - P1[1], u2 * P2[2] - P2[0], v2 * P2[2] - P2[1]])
        Xh = np.linalg.svd(A)[2][-1]
        X.append(Xh[:3] / Xh[3])
    return np.array(X)


def _sampson_px(F, x1, x2):
    a, b = np.c_[x1, np.ones(len(x1))], np.c_[x2, np.ones(len(x2))]
    Fa, Ftb = a @ F.T, b @ F
    return np.abs(np.sum(b * Fa, 1)) / np.sqrt(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2)


def _fundamental(img1, img2):
    R1, t1 = img1.cam_from_world().rotation.matrix(), img1.cam_from_world().translation
    R2, t2 = img2.cam_from_world().rotation.matrix(), img2.cam_from_world().translation
    R, t = R2 @ R1.T, t2 - R2 @ R1.T @ t1
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    K1, K2 = img1.camera.calibration_matrix(), img2.camera.calibration_matrix()
    return np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)


def test_real_matches_triangulate_consistently(fountain, strecha_root):
    """SIFT matches between two real map images agree with the imported ground-truth geometry:
    most obey its epipolar constraint, and DLT-triangulated with its poses they land in front of
    both cameras and reproject within 2 px. A wrong pose (a neighbour's) fails the same check."""
    m, rec, _, _ = fountain
    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = 2000
    options.sift.first_octave = 0  # no 2x upsampling: ~5x faster, still ~1k matches
    options.num_threads = 2
    extractor = pycolmap.FeatureExtractor.create(options)
    img_a, img_b, img_c = (rec.find_image_with_name(f"{SCENE}/images/{i:04d}.jpg") for i in (2, 3, 5))
    xa, da = _sift(m.images / img_a.name, extractor)
    xb, db = _sift(m.images / img_b.name, extractor)
    ia, ib = _mutual_ratio_matches(da, db)
    assert len(ia) >= 200
    pa, pb = xa[ia], xb[ib]

    err = _sampson_px(_fundamental(img_a, img_b), pa, pb)
    consistent = err < 2.0
    assert consistent.mean() > 0.7, f"only {consistent.mean():.0%} of matches fit the ground-truth geometry"
    X = _triangulate_dlt(_projection_matrix(img_a), _projection_matrix(img_b), pa[consistent], pb[consistent])
    reproj = []
    for image, x in ((img_a, pa[consistent]), (img_b, pb[consistent])):
        pix, depth = project(image.camera, image.cam_from_world(), X)
        assert np.all((depth > 2) & (depth < 50))  # the fountain is ~5-15 m from the cameras
        reproj.append(np.linalg.norm(pix - x, axis=1))
    reproj = np.concatenate(reproj)
    assert reproj.max() < 2.0 and np.median(reproj) < 0.5

    # control: the same matches against image 5's pose instead of image 3's do not fit
    wrong = _sampson_px(_fundamental(img_a, img_c), pa, pb)
    assert (wrong < 2.0).mean() < 0.1


def test_merged_scenes_keep_sites_apart(strecha_root, tmp_path):
    scenes = [strecha_root / s for s in ("fountain-P11", "entry-P10", "Herz-Jesus-P25")]
    m = load_manifest(import_strecha(scenes, tmp_path)).check().resolve()
    assert m.world_offsets == {"Herz-Jesus-P25": (1000.0, 0.0, 0.0)}  # fountain and entry share a frame
    rec, gt = read_model(m.model), read_poses(m.ground_truth)
    assert rec.num_reg_images() == 7 + 7 + 17 and len(gt) == 4 + 3 + 8
    cam_dir = strecha_root / "Herz-Jesus-P25" / "gt_dense_cameras"
    raw = read_strecha_camera(cam_dir / "0000.jpg.camera")
    herz = rec.find_image_with_name("Herz-Jesus-P25/images/0000.jpg")
    np.testing.assert_allclose(herz.projection_center(), raw.C + [1000.0, 0, 0], atol=1e-9)
    entry = rec.find_image_with_name("entry-P10/images/0000.jpg")
    np.testing.assert_allclose(entry.projection_center(),
                               read_strecha_camera(strecha_root / "entry-P10/gt_dense_cameras/0000.jpg.camera").C, atol=1e-9)
    # a world point of Herz-Jesus, moved with its scene, projects as in the raw file
    X = _points_in_front(cam_dir / "0001.jpg.camera", 20, seed=2)
    pix, _ = project(herz.camera, gt["Herz-Jesus-P25/images/0001.jpg"], X + [1000.0, 0, 0])
    np.testing.assert_allclose(pix, _raw_projection(cam_dir / "0001.jpg.camera", X, orthonormalize=True), rtol=0, atol=1e-6)


GOOD = ("2759.48 0 1520.69\n0 2764.16 1006.81\n0 0 1\n0 0 0\n"
        "0.450927 -0.0945642 -0.887537\n-0.892535 -0.0401974 -0.449183\n0.00679989 0.994707 -0.102528\n"
        "-7.28137 -7.57667 0.204446\n3072 2048\n")


def test_read_strecha_camera_matches_file(strecha_root):
    cam = read_strecha_camera(strecha_root / SCENE / "gt_dense_cameras" / "0000.jpg.camera")
    np.testing.assert_allclose(cam.K, [[2759.48, 0, 1520.69], [0, 2764.16, 1006.81], [0, 0, 1]])
    np.testing.assert_allclose(cam.C, [-7.28137, -7.57667, 0.204446])
    assert (cam.width, cam.height) == (3072, 2048)
    pose = cam.cam_from_world()
    np.testing.assert_allclose(-pose.rotation.matrix().T @ pose.translation, cam.C, atol=1e-9)
    np.testing.assert_allclose(pose.rotation.matrix(), cam.R.T, atol=2e-6)


@pytest.mark.parametrize("edit, line, message", [
    (lambda ls: ls[:8], 8, "expected 9 lines"),
    (lambda ls: ls + ["1 2 3"], 10, "expected 9 lines"),
    (lambda ls: ls[:1] + ["0 2764.16"] + ls[2:], 2, "K row 2: expected 3 numbers, got 2"),
    (lambda ls: ls[:5] + ["-0.892535 -0.0401974 oops"] + ls[6:], 6, "'oops' is not a number"),
    (lambda ls: ls[:3] + ["0.1 0 0"] + ls[4:], 4, "non-zero distortion"),
    (lambda ls: ["2759.48 3 1520.69"] + ls[1:], 1, "zero-skew"),
    (lambda ls: ls[:4] + ["0.45 -0.09 -0.88", "0.45 -0.09 -0.88"] + ls[6:], 5, "not a rotation"),
    (lambda ls: ls[:8] + ["3072 -2048"], 9, "height: -2048 is not positive"),
])
def test_malformed_camera_files_name_file_and_line(tmp_path, edit, line, message):
    path = tmp_path / "0000.jpg.camera"
    path.write_text("\n".join(edit(GOOD.splitlines())) + "\n")
    with pytest.raises(FormatError) as e:
        read_strecha_camera(path)
    assert e.value.path == path and e.value.line == line and message in str(e.value)
    assert str(e.value).startswith(f"{path}:{line}: ")


def test_missing_camera_file_and_missing_image(tmp_path):
    with pytest.raises(FormatError, match="no such file"):
        read_strecha_camera(tmp_path / "none.camera")
    scene = tmp_path / "toy-P1"
    (scene / "gt_dense_cameras").mkdir(parents=True)
    (scene / "images").mkdir()
    (scene / "gt_dense_cameras" / "0000.jpg.camera").write_text(GOOD)
    with pytest.raises(FormatError, match=r"0000\.jpg.*image of 0000\.jpg\.camera is missing"):
        import_strecha(scene, tmp_path / "out")


def test_cli_import_and_info(strecha_root, tmp_path, capsys):
    assert cli_main(["dataset", "import-strecha", str(strecha_root / "entry-P10"), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert str(tmp_path / "dataset.json") in out and "registered_images" in out
    assert cli_main(["dataset", "info", str(tmp_path / "dataset.json")]) == 0
    out = capsys.readouterr().out
    assert "images                      7" in out and "(3 poses, 0 queries without one)" in out
    (tmp_path / "queries.txt").unlink()
    assert cli_main(["dataset", "info", str(tmp_path)]) == 2
    assert "'queries'" in capsys.readouterr().err
