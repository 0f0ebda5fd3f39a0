"""The embedded scene: renders, is deterministic, reads back with the storage readers, agrees with
pycolmap's geometry, and looks enough like photographs for SIFT to detect and match on it."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import FuseLocError, UnknownNameError
from fuseloc.core.geometry import project
from fuseloc.pipeline.scene import get_preset, load_layout, make_scene, read_depth
from fuseloc.pipeline.scene.layout import FACADE, build_city
from fuseloc.pipeline.scene.render import (
    DATABASE_CONDITION,
    Intrinsics,
    SceneAssets,
    render_view,
)
from fuseloc.pipeline.scene.trajectories import database_poses
from fuseloc.storage.colmap import read_model
from fuseloc.storage.images import read_image
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.poses import read_poses
from fuseloc.storage.queries import read_query_list


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "dataset.json"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """The tiny preset rendered once on two worker processes; returns its folder."""
    out = tmp_path_factory.mktemp("scene") / "tiny"
    manifest = make_scene(out, "tiny", seed=0, workers=2)
    assert manifest == out / "dataset.json"
    return out


@pytest.fixture(scope="module")
def model(tiny) -> pycolmap.Reconstruction:
    return read_model(load_manifest(tiny / "dataset.json").resolve().model)


def _unproject(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points `[N x 3]` at z-depth `z` behind pixels `uv`, through pycolmap's own camera model."""
    xy = camera.cam_from_img(uv)
    pc = np.concatenate([xy * z[:, None], z[:, None]], axis=1)
    return pc @ cam_from_world.inverse().rotation.matrix().T + cam_from_world.inverse().translation


def _pose(model, name):
    image = model.find_image_with_name(name)
    return model.cameras[image.camera_id], image.cam_from_world()


def test_same_seed_same_bytes_any_worker_count(tiny, tmp_path):
    again = tmp_path / "again"
    make_scene(again, "tiny", seed=0, workers=1)
    a, b = _hashes(tiny), _hashes(again)
    assert len(a) > 60 and a == b


def test_other_seed_other_city(tiny):
    p = get_preset("tiny")
    other = build_city(p, seed=1)
    assert other.to_json()["quads"] != load_layout(tiny / "scene.json").to_json()["quads"]
    pose = database_poses(other, p)[0]
    intr = Intrinsics.from_fov(p.width, p.height, p.fov_deg)
    _, images = render_view(SceneAssets(other), intr, pose.R, pose.t, [DATABASE_CONDITION], 0, p.far)
    assert not np.array_equal(images["database"], read_image(tiny / "images" / pose.name))


def test_outputs_read_back_with_storage_readers(tiny, model):
    m = load_manifest(tiny / "dataset.json").check().resolve()
    assert model.num_images() == 24 and model.num_points3D() == 0
    (camera,) = model.cameras.values()
    assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (320, 240)
    for image in model.images.values():
        assert (m.images / image.name).is_file() and image.name.startswith("db/")
    queries = read_query_list(m.queries)
    gt = read_poses(m.ground_truth)
    assert len(queries) == 8 and {q.name for q in queries} == set(gt)
    assert {q.name.split("/")[1] for q in queries} == {"day", "night"}
    for q in queries:
        assert read_image(m.images / q.name).shape == (240, 320, 3)
    # the same pose under both conditions, and the conditions look different
    day, night = read_image(m.images / "query/day/q0000.png"), read_image(m.images / "query/night/q0000.png")
    assert gt["query/day/q0000.png"].matrix().tolist() == gt["query/night/q0000.png"].matrix().tolist()
    assert night.mean() < 0.5 * day.mean()


def test_layout_aliasing_and_landmarks(tiny):
    js = json.loads((tiny / "scene.json").read_text())
    layout = load_layout(tiny / "scene.json")
    uses = layout.design_uses()
    landmarks = set(js["landmarks"])
    assert len(landmarks) == 2 and all(len(uses[d]) == 1 for d in landmarks)
    shared = [d for d, q in uses.items() if len(q) > 1]
    assert len(shared) >= 5
    for d in shared:  # copies of a design stand on different buildings
        assert len({int(layout.building[q]) for q in uses[d]}) == len(uses[d])
    assert js["aliasing"]["num_shared_designs"] == len(shared)


def test_depth_projects_onto_its_pixels(tiny, model):
    rng = np.random.default_rng(0)
    for name in ["db/00002_c0.png", "db/00007_c1.png"]:
        camera, pose = _pose(model, name)
        depth = read_depth(tiny, name)
        assert depth.shape == (240, 320) and depth.dtype == np.float32
        rows, cols = np.nonzero(depth > 0)
        assert len(rows) > 0.5 * depth.size
        k = rng.choice(len(rows), 300, replace=False)
        uv = np.stack([cols[k] + 0.5, rows[k] + 0.5], axis=1)
        X = _unproject(camera, pose, uv, depth[rows[k], cols[k]].astype(np.float64))
        pix, z = project(camera, pose, X)
        # float32 depth limits the round trip to ~1e-7 relative; the ray geometry itself is exact
        assert np.abs(pix - uv).max() < 0.01
        # the points lie on the layout's surfaces (facade quads or the ground)
        surf = load_layout(tiny / "scene.json").surface_of_points(X, tol=0.02)
        assert (surf >= -1).mean() > 0.98


def test_neighbouring_depth_maps_agree(tiny, model):
    a, b = "db/00004_c0.png", "db/00005_c0.png"
    cam, pose_a = _pose(model, a)
    _, pose_b = _pose(model, b)
    da, db_ = read_depth(tiny, a), read_depth(tiny, b)
    rows, cols = np.nonzero(da > 0)
    uv = np.stack([cols + 0.5, rows + 0.5], axis=1)
    X = _unproject(cam, pose_a, uv, da[rows, cols].astype(np.float64))
    pix, z = project(cam, pose_b, X)
    inside = np.all((pix >= 1) & (pix < [cam.width - 1, cam.height - 1]), axis=1) & (z > 0)
    assert inside.mean() > 0.3
    # nearest-pixel lookup in B: compare depths (bilinear would blur across edges)
    pi = np.floor(pix[inside]).astype(int)
    zb = db_[pi[:, 1], pi[:, 0]].astype(np.float64)
    rel = np.abs(zb - z[inside]) / z[inside]
    assert np.median(rel) < 0.01
    assert (rel < 0.05).mean() > 0.8  # the rest: occlusions and silhouette pixels


@pytest.fixture(scope="module")
def sift():
    from fuseloc.core.features import FeatureConfig
    from fuseloc.pipeline.features.registry import get_extractor

    return get_extractor(FeatureConfig(name="sift", max_keypoints=2048, resize_max=None))


def test_sift_detects_and_matches_with_true_geometry(tiny, model, sift):
    a, b = "db/00004_c0.png", "db/00005_c0.png"
    fa, fb = (sift.extract(read_image(tiny / "images" / n)) for n in (a, b))
    assert len(fa) > 400 and len(fb) > 400
    # mutual nearest neighbours passing Lowe's ratio test
    dist = 2 - 2 * fa.descriptors @ fb.descriptors.T
    nn_ab, nn_ba = dist.argmin(1), dist.argmin(0)
    two = np.sort(dist, axis=1)[:, :2]
    ok = (nn_ba[nn_ab] == np.arange(len(fa))) & (np.sqrt(two[:, 0]) < 0.8 * np.sqrt(two[:, 1]))
    ia = np.flatnonzero(ok)
    assert len(ia) > 60
    # transfer A's keypoints into B with A's depth map and the true poses
    cam, pose_a = _pose(model, a)
    _, pose_b = _pose(model, b)
    da = read_depth(tiny, a)
    kp = fa.keypoints[ia].astype(np.float64)
    z = da[np.clip(kp[:, 1].astype(int), 0, 239), np.clip(kp[:, 0].astype(int), 0, 319)].astype(np.float64)
    valid = z > 0
    pix, _ = project(cam, pose_b, _unproject(cam, pose_a, kp[valid], z[valid]))
    err = np.linalg.norm(pix - fb.keypoints[nn_ab[ia][valid]], axis=1)
    assert (err < 3.0).mean() > 0.7, np.percentile(err, [25, 50, 75])


def test_unknown_preset_is_a_clear_error(tmp_path):
    with pytest.raises(UnknownNameError, match="scene preset 'huge'"):
        make_scene(tmp_path / "x", "huge")
    assert not (tmp_path / "x").exists()
    (tmp_path / "notes.txt").write_text("not a scene")
    with pytest.raises(FuseLocError, match="not empty"):
        make_scene(tmp_path, "tiny")


def test_facades_are_textured_not_flat(tiny, model):
    # few 8x8 patches of facade pixels are flat (std < 1.5 grey levels): textures, not flat colours
    name = "db/00003_c0.png"
    image = read_image(tiny / "images" / name).astype(np.float32).mean(axis=2)
    depth = read_depth(tiny, name)
    rows, cols = np.mgrid[0:240, 0:320]
    camera, pose = _pose(model, name)
    uv = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)
    X = _unproject(camera, pose, uv, depth.ravel().astype(np.float64))
    layout = load_layout(tiny / "scene.json")
    surf = layout.surface_of_points(X, tol=0.02).reshape(240, 320)
    facade = (surf >= 0) & (depth > 0)
    facade[facade] = layout.kind[surf[facade]] == FACADE
    patches = image.reshape(30, 8, 40, 8).std(axis=(1, 3))
    on_facade = facade.reshape(30, 8, 40, 8).all(axis=(1, 3))
    assert on_facade.sum() > 200
    assert (patches[on_facade] < 1.5).mean() < 0.05


def test_cli_lists_presets(capsys):
    from fuseloc.jobs.cli import main

    assert main(["scene", "presets"]) == 0
    out = capsys.readouterr().out
    assert {line.split()[0] for line in out.splitlines()} == {"tiny", "small", "city"}
    assert main(["scene", "make", "--preset", "huge", "/nonexistent/x"]) == 2
