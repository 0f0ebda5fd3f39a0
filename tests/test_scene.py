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
    assert {line.split()[0] for line in out.splitlines()} == {"tiny", "small", "small-bench", "demo", "city"}
    assert main(["scene", "make", "--preset", "huge", "/nonexistent/x"]) == 2


# ----------------------------------------------------------------------------------------------
# The renderer against a deliberately simple one. The renderer is batched for speed (culling,
# front-to-back occlusion of quad windows, (ray, quad) pairs for the silhouette samples, packed
# textures sampled at every mip level at once, channels-first shading, octaves evaluated only
# where they show). The reference below is the same image model written the plain way, as the
# renderer was before it was made fast: every quad that faces the camera against every ray, in
# quad order; textures sampled one texture and one mip level at a time; colours `[N x 3]`; every
# noise octave everywhere. Tolerance: per image, mean absolute difference under 0.05 grey levels,
# at most 0.1 % of the values more than 1 grey level apart (in practice they agree exactly).


def _ref_noise(nz, x, y):
    xi, yi = np.floor(x), np.floor(y)
    fx, fy = (x - xi).astype(np.float32), (y - yi).astype(np.float32)
    xi, yi = xi.astype(np.int64) & 255, yi.astype(np.int64) & 255

    def h(a, b):
        return nz.values[nz.perm[(nz.perm[a] + b) & 255]]

    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    x1, y1 = (xi + 1) & 255, (yi + 1) & 255
    top = h(xi, yi) * (1 - sx) + h(x1, yi) * sx
    bot = h(xi, y1) * (1 - sx) + h(x1, y1) * sx
    return top * (1 - sy) + bot * sy


def _ref_fbm(nz, x, y, footprint, freq, octaves, gain=0.6):
    out, amp = np.zeros(len(x), np.float32), 1.0
    for k in range(octaves):
        fade = np.clip(2.0 - 4.0 * footprint * freq, 0.0, 1.0).astype(np.float32)
        c, s = np.cos(1.1 * k), np.sin(1.1 * k)
        out += amp * fade * _ref_noise(nz, (c * x - s * y) * freq + 17.3 * k, (s * x + c * y) * freq - 9.1 * k)
        amp, freq = amp * gain, freq * 2.0
    return out


def _ref_cast(assets, C, d, far):
    """Nearest hit of rays `d` `[N x 3]`: every front-facing quad in turn, a hit replacing the
    current one only when strictly nearer (so on ties the lowest id, or the ground, wins)."""
    from fuseloc.pipeline.scene.raycast import EPS, GROUND, SKY

    L = assets.layout
    norm = np.linalg.norm(d, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d[:, 2] < 0, -C[2] / d[:, 2], np.inf)
    q = np.where(s * norm < far, GROUND, SKY)
    s = np.where(q == GROUND, s, np.inf)
    for k in np.flatnonzero(L.sign * (C[L.axis] - L.coord) > 1e-9):
        a = L.axis[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            sk = (L.coord[k] - C[a]) / d[:, a]
        hit = (sk > 0) & (sk < s) & (sk * norm < far)
        for b in {0, 1, 2} - {a}:
            X = C[b] + sk * d[:, b]
            hit &= (X >= L.lo[k, b] - EPS) & (X <= L.hi[k, b] + EPS)
        s[hit], q[hit] = sk[hit], k
    return s, q


def _ref_sample(tex, u, v, lod):
    """Trilinear lookup, `[N x 4]`, one mip level at a time from the plain pyramid."""
    levels = tex.levels
    lod = np.clip(lod, 0.0, len(levels) - 1.0)
    l0 = np.floor(lod).astype(np.int64)
    frac = (lod - l0).astype(np.float32)[:, None]

    def bilinear(lev, u, v):
        img = levels[lev]
        h, w = img.shape[:2]
        x, y = u * (w / tex.shape[1]) - 0.5, v * (h / tex.shape[0]) - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32)[:, None], (y - y0).astype(np.float32)[:, None]
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        if tex.wrap:
            xa, xb, ya, yb = x0 % w, (x0 + 1) % w, y0 % h, (y0 + 1) % h
        else:
            xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
            ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
        top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
        bot = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
        return top * (1 - fy) + bot * fy

    out = np.zeros((len(u), 4), np.float32)
    for lev in np.unique(l0):
        m = l0 == lev
        a = bilinear(lev, u[m], v[m])
        if lev + 1 < len(levels):
            a = a * (1 - frac[m]) + bilinear(lev + 1, u[m], v[m]) * frac[m]
        out[m] = a
    return out / 255.0


def _ref_ground(assets, x, y, fp):
    from fuseloc.pipeline.scene.textures import box_filtered_stripes as stripes

    L, nz = assets.layout, assets.noise
    P, S, sw = L.period, L.street_width, L.sidewalk_width
    mx, my = np.mod(x, P), np.mod(y, P)
    inside = (x >= 0) & (x <= L.extent[0]) & (y >= 0) & (y <= L.extent[1])
    in_x, in_y = inside & (my < S), inside & (mx < S)
    road = (in_x & (my >= sw) & (my < S - sw)) | (in_y & (mx >= sw) & (mx < S - sw))
    walk = (in_x | in_y) & ~road
    grain = _ref_fbm(nz, x, y, fp, 0.4, 9)
    dash = stripes(x, fp, 6.0, 3.0) * stripes(my, fp, P, 0.14, S / 2 - 0.07) * in_x * ~in_y
    dash += stripes(y, fp, 6.0, 3.0) * stripes(mx, fp, P, 0.14, S / 2 - 0.07) * in_y * ~in_x
    lum = (0.30 + 0.05 * grain) * (1 - dash) + 0.85 * dash
    out = lum[:, None] * np.array([1.0, 1.0, 1.02], np.float32)
    joints = np.maximum(stripes(x, fp, 0.6, 0.02), stripes(y, fp, 0.6, 0.02))
    slab = nz.values[(np.floor(x / 0.6).astype(np.int64) * 73 + np.floor(y / 0.6).astype(np.int64) * 151) & 255]
    wl = (0.58 + 0.04 * slab * np.clip(1.5 - fp / 0.3, 0, 1) + 0.05 * grain) * (1 - 0.35 * joints)
    curb = np.zeros(len(x), np.float32)
    for m, c in ((my, in_x), (mx, in_y)):
        curb = np.maximum(curb, (stripes(m, fp, P, 0.2, sw - 0.2) + stripes(m, fp, P, 0.2, S - sw)) * c)
    wl = wl * (1 - curb) + 0.75 * curb
    out[walk] = (wl[:, None] * np.array([1.0, 0.98, 0.95], np.float32))[walk]
    g = ~inside
    gl = 0.5 + 0.25 * grain[g] + 0.2 * _ref_fbm(nz, x[g] * 0.05, y[g] * 0.05, fp[g] * 0.05, 1.0, 3)
    out[g] = gl[:, None] * np.array([0.38, 0.5, 0.25], np.float32)
    return out


def _ref_shade(assets, intr, R, t, s, q, d, far):
    """Day and night radiance `[N x 3]` of rays `d` that hit `q` at z-depth `s`."""
    from fuseloc.pipeline.scene.layout import ROOF
    from fuseloc.pipeline.scene.raycast import GROUND, SKY

    L = assets.layout
    C = -R.T @ t
    du, dv = R[0] / intr.fx, R[1] / intr.fy
    hor_day, hor_night = np.array([0.80, 0.85, 0.90], np.float32), np.array([0.07, 0.065, 0.07], np.float32)
    day, night = np.zeros((len(s), 3), np.float32), np.zeros((len(s), 3), np.float32)
    sky = q == SKY
    n = d[sky] / np.linalg.norm(d[sky], axis=1, keepdims=True)
    el = np.sqrt(np.clip(n[:, 2], 0, 1))[:, None]
    sd = hor_day + (np.array([0.36, 0.55, 0.86], np.float32) - hor_day) * el
    up = n[:, 2] > 0.02
    sc = (800.0 - C[2]) / n[up, 2]
    clouds = _ref_fbm(assets.noise, C[0] + sc * n[up, 0], C[1] + sc * n[up, 1], sc * 0.004, 1 / 400.0, 6)
    cl = np.clip(clouds * 1.2 + 0.1, 0, 1)[:, None]
    sd[up] = sd[up] * (1 - 0.8 * cl) + 0.95 * 0.8 * cl
    day[sky], night[sky] = sd, hor_night + (np.array([0.01, 0.015, 0.03], np.float32) - 0.07) * el

    solid = ~sky
    s, q, d = s[solid], q[solid], d[solid]
    k = np.arange(len(q))
    X = C + s[:, None] * d
    axis = np.where(q >= 0, L.axis[np.maximum(q, 0)], 2)
    # world derivatives of the hit point per pixel step: dX/du = s (d_u - d (n.d_u)/(n.d))
    Xu = s[:, None] * (du - d * (du[axis] / d[k, axis])[:, None])
    Xv = s[:, None] * (dv - d * (dv[axis] / d[k, axis])[:, None])
    albedo, emis, light = np.zeros((len(q), 3), np.float32), np.zeros(len(q), np.float32), np.zeros(len(q), np.float32)
    g = q == GROUND
    fp = np.maximum(np.linalg.norm(Xu[g], axis=1), np.linalg.norm(Xv[g], axis=1))
    albedo[g], light[g] = _ref_ground(assets, X[g, 0], X[g, 1], fp), assets.ground_light
    w = ~g
    qq, kw = q[w], np.arange(w.sum())
    ua, va = L.u_axis[qq], L.v_axis[qq]
    us, vs = L.u_sign[qq] * L.texels_per_m, L.v_sign[qq] * L.texels_per_m
    U = us * (X[w][kw, ua] - L.u_ref[qq]) + L.tex_origin[qq, 0]
    V = vs * (X[w][kw, va] - L.v_ref[qq]) + L.tex_origin[qq, 1]
    fpt = np.maximum(np.hypot(us * Xu[w][kw, ua], vs * Xu[w][kw, va]), np.hypot(us * Xv[w][kw, ua], vs * Xv[w][kw, va]))
    lod = np.log2(np.maximum(fpt, 1e-6))
    rgba = np.zeros((len(qq), 4), np.float32)
    for ti in np.unique(L.texture[qq]):
        m = L.texture[qq] == ti
        rgba[m] = _ref_sample(assets.texture(int(ti)), U[m], V[m], lod[m])
    albedo[w], emis[w] = rgba[:, :3], rgba[:, 3]
    occl = np.where(L.kind[qq] == ROOF, 1.0, 1.0 - 0.3 * np.exp(-X[w][:, 2] / 0.6))
    light[w] = assets.quad_light[qq] * occl
    fog = (1.0 - np.exp(-3.0 * s * np.linalg.norm(d, axis=1) / far)).astype(np.float32)[:, None]
    dayc = albedo * (light[:, None] * np.array([1.0, 0.98, 0.93], np.float32))
    window_light = emis[:, None] * np.array([1.35, 1.05, 0.65], np.float32) * (0.35 + 0.65 * albedo)
    nightc = albedo * np.array([0.05, 0.055, 0.07], np.float32) + window_light
    day[solid] = dayc * (1 - fog) + hor_day * fog
    night[solid] = nightc * (1 - fog) + hor_night * fog
    return day, night


def _reference_view(assets, intr, R, t, far):
    """(z-depth `[H x W]` float32, day and night radiance `[H x W x 3]`) of one pose."""
    from fuseloc.pipeline.scene.raycast import pixel_rays

    C = -R.T @ t
    d = pixel_rays(intr, R).reshape(-1, 3)
    s, q = _ref_cast(assets, C, d, far)
    day, night = _ref_shade(assets, intr, R, t, s, q, d, far)
    H, W = intr.height, intr.width
    surf, day, night = q.reshape(H, W), day.reshape(H, W, 3), night.reshape(H, W, 3)
    # silhouettes: the mean of 4 rotated-grid samples
    edge = np.zeros((H, W), bool)
    dx, dy = surf[:, 1:] != surf[:, :-1], surf[1:] != surf[:-1]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    ys, xs = np.nonzero(edge)
    offsets = np.array([[-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]])
    u = (xs[None, :] + 0.5 + offsets[:, :1] - intr.cx) / intr.fx
    v = (ys[None, :] + 0.5 + offsets[:, 1:] - intr.cy) / intr.fy
    ds = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ R
    ss, qs = _ref_cast(assets, C, ds, far)
    dsub, nsub = _ref_shade(assets, intr, R, t, ss, qs, ds, far)
    day[ys, xs] = dsub.reshape(4, -1, 3).mean(axis=0)
    night[ys, xs] = nsub.reshape(4, -1, 3).mean(axis=0)
    depth = np.where(np.isfinite(s), s, 0.0).astype(np.float32).reshape(H, W)
    return depth, day, night


def test_renderer_matches_simple_reference(tiny):
    """The tiny preset's images and depth maps, as `make_scene` wrote them, against the reference
    renderer above: within the tolerance stated there."""
    from fuseloc.pipeline.scene.render import CONDITIONS, apply_condition
    from fuseloc.pipeline.scene.trajectories import query_poses

    p = get_preset("tiny")
    layout = build_city(p, seed=0)
    assets = SceneAssets(layout)
    intr = Intrinsics.from_fov(p.width, p.height, p.fov_deg)
    db, queries = database_poses(layout, p), query_poses(layout, p, 0)
    views = [(db[i], [(DATABASE_CONDITION, db[i].name, [0, 3, i], 0)]) for i in (2, 13)]
    views += [(queries[i], [(CONDITIONS[c], f"query/{c}/{queries[i].name}", [0, 4, i], k)
                            for k, c in enumerate(p.conditions)]) for i in (1,)]
    for pose, shots in views:
        depth, day, night = _reference_view(assets, intr, pose.R, pose.t, p.far)
        assert np.array_equal(read_depth(tiny, shots[0][1]), depth)
        for cond, name, seed, k in shots:
            ref = apply_condition(day, night, cond, np.random.default_rng([*seed, k])).astype(np.int16)
            diff = np.abs(read_image(tiny / "images" / name).astype(np.int16) - ref)
            assert diff.mean() < 0.05 and (diff > 1).mean() < 1e-3, (name, diff.mean(), (diff > 1).mean(), diff.max())
