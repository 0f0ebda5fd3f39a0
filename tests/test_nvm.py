"""NVM_V3 reader/writer and its conversion to COLMAP conventions (storage/nvm.py).

Fixtures are built from known cameras and 3D points: the measurement of a point is its exact
projection written relative to the image centre, so the converted model must reproduce the
projection in COLMAP pixels."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import FormatError
from fuseloc.core.geometry import camera_center, project, rigid
from fuseloc.storage.nvm import (
    NVMCamera,
    NVMModel,
    colmap_camera,
    nvm_to_reconstruction,
    radial_conversion_error_px,
    read_nvm,
    to_centered,
    write_nvm,
)

W, H, F = 160, 120, 140.0


def _rot(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return Rx @ Ry


def _distort_visualsfm(u: np.ndarray, k: float, f: float) -> np.ndarray:
    """The measurement m with m (1 + k |m/f|^2) = u (VisualSFM's model), by fixed-point iteration."""
    m = u.copy()
    for _ in range(50):
        m = u / (1 + k * np.sum((m / f) ** 2, axis=1, keepdims=True))
    return m


def make_nvm(radial: float = 0.0, n_points: int = 12, seed: int = 0):
    """(NVMModel, true poses [Rigid3d], points [P x 3]) with exact measurements."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-1.5, -1, 4], [1.5, 1, 7], (n_points, 3))
    poses = [rigid(_rot(yaw, pitch), -_rot(yaw, pitch) @ np.array(c))
             for yaw, pitch, c in [(0, 0, (0, 0, 0)), (6, -3, (-0.6, 0.1, 0.2)), (-8, 2, (0.7, -0.1, -0.3))]]
    cameras, point, image, feature, xy = [], [], [], [], []
    for i, pose in enumerate(poses):
        cam = NVMCamera.from_pose(f"./seq/img{i}.jpg", F + 3 * i, pose, radial)
        cameras.append(cam)
        pix, depth = project(colmap_camera(NVMCamera(cam.name, cam.focal, cam.quaternion_wxyz, cam.center), W, H), pose, xyz)
        assert np.all(depth > 0)
        m = to_centered(pix, W, H)
        if radial:
            m = _distort_visualsfm(m, radial, cam.focal)
        for p in range(n_points):
            if i == 2 and p % 3 == 0:
                continue  # not every point is seen by every image
            point.append(p), image.append(i), feature.append(100 + p), xy.append(m[p])
    model = NVMModel(tuple(cameras), xyz, rng.integers(0, 256, (n_points, 3)).astype(np.uint8),
                     np.array(point), np.array(image), np.array(feature), np.array(xy))
    return model, poses, xyz


def max_reprojection_error(rec: pycolmap.Reconstruction) -> float:
    worst = 0.0
    for pid, p in rec.points3D.items():
        for el in p.track.elements:
            image = rec.images[el.image_id]
            pix, _ = project(image.camera, image.cam_from_world(), p.xyz[None])
            worst = max(worst, float(np.linalg.norm(pix[0] - image.points2D[el.point2D_idx].xy)))
    return worst


def test_roundtrip_keeps_every_field(tmp_path):
    model, _, _ = make_nvm(radial=-0.05)
    back = read_nvm(write_nvm(model, tmp_path / "m.nvm"))
    assert [c.name for c in back.cameras] == [c.name for c in model.cameras]
    for a, b in zip(back.cameras, model.cameras):
        assert a.focal == b.focal and a.radial == b.radial
        np.testing.assert_allclose(a.quaternion_wxyz, b.quaternion_wxyz, atol=1e-15)
        np.testing.assert_array_equal(a.center, b.center)
    np.testing.assert_array_equal(back.xyz, model.xyz)
    np.testing.assert_array_equal(back.rgb, model.rgb)
    # the file groups measurements by point: compare them in (point, image) order
    a, b = np.lexsort((back.image, back.point)), np.lexsort((model.image, model.point))
    for attr in ("point", "image", "feature", "xy"):
        np.testing.assert_array_equal(getattr(back, attr)[a], getattr(model, attr)[b])


def test_centre_and_pose_conventions(tmp_path):
    model, poses, xyz = make_nvm()
    text = write_nvm(model, tmp_path / "m.nvm").read_text().splitlines()
    # camera line: name focal qw qx qy qz, then the CENTRE (not the translation)
    fields = text[4].split()
    np.testing.assert_allclose([float(v) for v in fields[6:9]], camera_center(poses[1]), atol=1e-12)
    rec = nvm_to_reconstruction(read_nvm(tmp_path / "m.nvm"), {c.name: (W, H) for c in model.cameras})
    assert rec.num_images() == 3 and rec.num_points3D() == len(xyz)
    for k, pose in enumerate(poses):
        image = rec.find_image_with_name(f"./seq/img{k}.jpg")
        assert image.camera.principal_point_x == W / 2 and image.camera.principal_point_y == H / 2
        np.testing.assert_allclose(camera_center(image.cam_from_world()), camera_center(pose), atol=1e-9)
        # the stored 2D point is the measurement plus the image centre, and the true projection
        mine = model.xy[model.image == k]
        got = np.array([p.xy for p in image.points2D])
        np.testing.assert_allclose(got, mine + [W / 2, H / 2], atol=1e-9)
        pix, _ = project(image.camera, pose, xyz[model.point[model.image == k]])
        np.testing.assert_allclose(got, pix, atol=1e-6)
    assert max_reprojection_error(rec) < 1e-6


def test_radial_distortion_converts_within_a_pixel():
    model, _, _ = make_nvm(radial=-0.08)
    errors = [radial_conversion_error_px(c, W, H) for c in model.cameras]
    assert 0 < max(errors) < 1.0
    rec = nvm_to_reconstruction(model, lambda name: (W, H), rename=lambda n: n[2:])
    assert rec.find_image_with_name("seq/img0.jpg") is not None
    assert rec.cameras[1].params[3] == pytest.approx(0.08)  # SIMPLE_RADIAL k = -radial
    assert max_reprojection_error(rec) < 1.0


def test_distortion_that_simple_radial_cannot_hold_is_refused():
    model, _, _ = make_nvm(radial=-0.9)
    with pytest.raises(FormatError, match="cannot be converted to SIMPLE_RADIAL"):
        nvm_to_reconstruction(model, lambda name: (W, H))


@pytest.mark.parametrize("edit, line, message", [
    (lambda t: t.replace("\n3\n", "\nthree\n", 1), 3, "bad camera count line"),
    (lambda t: t.replace("\n3\n", "\n3 4\n", 1), 3, "bad camera count line"),
    (lambda t: t.replace(" 0\n\n12\n", " 0\n\n-12\n", 1), 8, "bad point count line"),
    (lambda t: t.replace(" 0\n", "\n", 1), 4, "expected 11 fields"),
    (lambda t: t.replace("./seq/img1.jpg 143.0", "./seq/img1.jpg 1x3", 1), 5, "not a number"),
    (lambda t: t.replace("NVM_V3", "NVM_V3_R9T", 1), 1, "not supported"),
])
def test_malformed_files_name_file_and_line(tmp_path, edit, line, message):
    model, _, _ = make_nvm()
    path = write_nvm(model, tmp_path / "m.nvm")
    path.write_text(edit(path.read_text()))
    with pytest.raises(FormatError, match=message) as err:
        read_nvm(path)
    assert err.value.path == path and err.value.line == line
    assert str(err.value).startswith(f"{path}:{line}:")


def test_point_lines_are_checked(tmp_path):
    model, _, _ = make_nvm()
    path = write_nvm(model, tmp_path / "m.nvm")
    lines = path.read_text().splitlines()
    first_point = lines.index("12") + 1
    original = lines[first_point]
    fields = original.split()
    lines[first_point] = " ".join(fields[:-1])  # one number short
    path.write_text("\n".join(lines))
    with pytest.raises(FormatError, match="measurement") as err:
        read_nvm(path)
    assert err.value.line == first_point + 1
    fields[7] = "9"  # camera index 9 of 3
    lines[first_point] = " ".join(fields)
    path.write_text("\n".join(lines))
    with pytest.raises(FormatError, match="out of range") as err:
        read_nvm(path)
    assert err.value.line == first_point + 1
    lines[first_point] = original
    path.write_text("\n".join(lines[:first_point + 1]))
    with pytest.raises(FormatError, match="file ends after 1 of 12 points"):
        read_nvm(path)
