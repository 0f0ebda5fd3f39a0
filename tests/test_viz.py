"""Quick-look pictures: the in-frustum classifier behind the paper's Figure 2, the up axis of
the map view, and every plot written as a valid PNG (on a real Strecha image and its cameras).
Map points are placed from the real poses (no triangulation here: that is the map builder's
test); a COLMAP model of them is only what the map plots draw."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from fuseloc.core.errors import FuseLocError, ShapeError
from fuseloc.core.geometry import camera_center, project, rigid
from fuseloc.pipeline import viz
from fuseloc.pipeline.evaluation import evaluate
from fuseloc.pipeline.query_outcomes import query_outcomes
from fuseloc.storage.colmap import add_posed_image
from fuseloc.storage.images import read_image
from fuseloc.storage.strecha import scene_cameras


@pytest.fixture(scope="module")
def fountain(strecha_root):
    scene = strecha_root / "fountain-P11"
    cams = {name: (c.colmap_camera(), c.cam_from_world()) for name, c in scene_cameras(scene)}
    return scene, cams


def _backproject(camera, cam_from_world, pixels, depth) -> np.ndarray:
    """World points seen at `pixels` `[N x 2]` at camera-frame depth `depth` `[N]`."""
    rays = np.c_[camera.cam_from_img(np.asarray(pixels, dtype=np.float64)), np.ones(len(pixels))]
    pc = rays * np.asarray(depth, dtype=np.float64)[:, None]
    R, t = cam_from_world.rotation.matrix(), cam_from_world.translation
    return (pc - t) @ R  # x_w = R^T (x_c - t)


def _png_ok(path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_in_frustum_behind_outside_inside(fountain):
    _, cams = fountain
    cam, pose = cams["0004.jpg"]
    W, H = cam.width, cam.height
    inside_px = [[0.5, 0.5], [W / 2, H / 2], [W - 1, H - 1], [10.0, H - 10.0]]
    outside_px = [[-20.0, H / 2], [W + 30.0, 100.0], [W / 2, -1.0], [W / 2, H + 400.0]]
    pts_in = _backproject(cam, pose, inside_px, [3.0, 8.0, 12.0, 20.0])
    pts_out = _backproject(cam, pose, outside_px, [5.0] * 4)
    pts_behind = _backproject(cam, pose, inside_px, [-3.0, -8.0, -12.0, -20.0])  # same pixels, behind
    pts = np.vstack([pts_in, pts_out, pts_behind])
    got = viz.in_frustum(cam, pose, pts)
    assert got.tolist() == [True] * 4 + [False] * 8
    # max_depth cuts the far ones only.
    assert viz.in_frustum(cam, pose, pts_in, max_depth=10.0).tolist() == [True, True, False, False]
    assert viz.in_frustum(cam, pose, np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ShapeError, match="points3D"):
        viz.in_frustum(cam, pose, np.zeros((4, 2)))


def test_in_frustum_rejects_points_folded_in_by_distortion():
    """With strong barrel distortion a point 56 degrees off axis projects back into the image;
    it is outside the field of view all the same."""
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[400.0, 320.0, 240.0, -0.5])
    pose = rigid(np.eye(3), np.zeros(3))
    folded = np.array([[1.5, 0.0, 1.0]])  # normalized r = 1.5: r (1 + k r^2) = -0.19
    central = np.array([[0.1, 0.05, 1.0]])
    pix, _ = project(cam, pose, folded)
    assert 0 <= pix[0, 0] <= 640 and 0 <= pix[0, 1] <= 480  # the naive test would say inside
    assert viz.in_frustum(cam, pose, np.vstack([folded, central])).tolist() == [False, True]


def test_border_placement_points_towards_the_point(fountain):
    _, cams = fountain
    cam, pose = cams["0004.jpg"]
    pts = _backproject(cam, pose, [[-500.0, cam.height / 2], [cam.width / 2, cam.height + 900.0]], [5.0, 5.0])
    b = viz._to_border(cam, pose, pts)
    margin = 0.005 * cam.width
    # On the edge, on the line from the principal point towards the (pinhole) projection.
    cx, cy = cam.principal_point_x, cam.principal_point_y
    assert b[0] == pytest.approx([margin, cy + cx / (cx + 500) * (cam.height / 2 - cy)], abs=1e-6)
    row = cam.height - cy
    assert b[1] == pytest.approx([cx + row / (row + 900) * (cam.width / 2 - cx), cam.height - margin], abs=1e-6)


def test_plot_matched_points_figure2(tmp_path, fountain):
    scene, cams = fountain
    cam, pose = cams["0004.jpg"]
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [cam.width, cam.height], size=(60, 2))
    inside = _backproject(cam, pose, px, rng.uniform(4, 15, 60))
    # Wrong matches elsewhere in the map: beside and behind the camera.
    outside = _backproject(cam, pose, rng.uniform([-3000, -2000], [6000, 4000], size=(40, 2)) * [1, 1],
                           rng.uniform(4, 15, 40))
    outside = outside[~viz.in_frustum(cam, pose, outside)]
    behind = _backproject(cam, pose, px[:10], -np.ones(10) * 5)
    pts = np.vstack([inside, outside, behind])
    image = read_image(scene / "images" / "0004.jpg")
    out = viz.plot_matched_points(image, cam, pose, pts, tmp_path / "fig2.png")
    assert out == tmp_path / "fig2.png" and _png_ok(out)
    # The paper's version: each match drawn at the query keypoint it came from.
    kp = rng.uniform([0, 0], [cam.width, cam.height], size=(len(pts), 2))
    assert _png_ok(viz.plot_matched_points(image, cam, pose, pts, tmp_path / "fig2_kp.png", keypoints=kp, max_depth=12))
    with pytest.raises(ShapeError, match="camera is 3072 x 2048"):
        viz.plot_matched_points(image[::2, ::2], cam, pose, pts, tmp_path / "x.png")


def test_plot_keypoints(tmp_path, fountain):
    from scipy import ndimage

    scene, _ = fountain
    image = read_image(scene / "images" / "0000.jpg")
    # Keypoints: the 500 strongest local maxima of gradient magnitude at 1/8 scale.
    grad = ndimage.gaussian_gradient_magnitude(image[::8, ::8].mean(axis=2), 1.5)
    peaks = np.argwhere(grad == ndimage.maximum_filter(grad, size=9))
    peaks = peaks[np.argsort(-grad[tuple(peaks.T)])[:500]]
    kp = (peaks[:, ::-1] + 0.5) * 8  # (row, col) at 1/8 scale -> COLMAP (x, y) in full pixels
    assert len(kp) == 500
    out = viz.plot_keypoints(scene / "images" / "0000.jpg", kp, tmp_path / "kp.png", scores=np.linspace(0, 1, len(kp)))
    assert out == tmp_path / "kp.png" and _png_ok(out)
    with pytest.raises(ShapeError, match="keypoints"):
        viz.plot_keypoints(image, kp[:, :1], tmp_path / "bad.png")


def _ring(up: np.ndarray, n: int = 12, look_down: bool = False) -> list[pycolmap.Rigid3d]:
    """Upright cameras on a circle in the plane orthogonal to `up`, looking at its centre
    (or straight down at the ground)."""
    e1 = np.cross(up, [0.3, 0.4, 0.5]); e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    poses = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = 10 * (np.cos(a) * e1 + np.sin(a) * e2)
        z = -up if look_down else -c / np.linalg.norm(c)
        y = -e2 if look_down else -up  # image 'down'
        x = np.cross(y, z)
        R = np.stack([x, y, z])  # rows: camera axes in world
        poses.append(rigid(R, -R @ c))
    return poses


def test_topdown_up_axis():
    up = Rotation.from_rotvec([0.4, -0.7, 0.2]).apply([0.0, 0.0, 1.0])
    for look_down in (False, True):
        basis = viz.topdown_axes(_ring(up, look_down=look_down))
        assert basis[2] @ up == pytest.approx(1.0, abs=1e-9)  # least variance, sign from the cameras
        assert np.linalg.det(basis) == pytest.approx(1.0)  # right-handed: seen from above, not mirrored
    # Cameras along one street (two small variances): fall back to the cameras' own up.
    line = [rigid(p.rotation.matrix(), -p.rotation.matrix() @ (camera_center(_ring(up)[0]) + s * np.cross(up, [1, 0, 0])))
            for p, s in zip([_ring(up)[0]] * 6, range(6))]
    assert viz.topdown_axes(line)[2] @ up == pytest.approx(1.0, abs=1e-6)
    given = np.array([0.0, 1.0, 0.0])
    assert viz.topdown_axes(_ring(up), up=given)[2] == pytest.approx(given)


def _fountain_model(cams, names) -> pycolmap.Reconstruction:
    """The database cameras, plus points on the region all of them look at (from the real
    poses: pixels of each image back-projected to the depth where the optical axes meet)."""
    rec = pycolmap.Reconstruction()
    rng = np.random.default_rng(1)
    for n in names:
        add_posed_image(rec, n, *cams[n])
    # Least-squares meeting point of the optical axes.
    A, b = np.zeros((3, 3)), np.zeros(3)
    for n in names:
        c, d = camera_center(cams[n][1]), cams[n][1].rotation.matrix()[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    target = np.linalg.solve(A, b)
    for n in names:
        cam, pose = cams[n]
        depth = np.linalg.norm(target - camera_center(pose))
        px = rng.uniform([0, 0], [cam.width, cam.height], size=(300, 2))
        for xyz in _backproject(cam, pose, px, depth * rng.uniform(0.9, 1.1, 300)):
            rec.add_point3D(xyz, pycolmap.Track(), rng.integers(0, 255, 3).astype(np.uint8))
    return rec


def test_map_and_query_plots(tmp_path, fountain):
    _, cams = fountain
    names = sorted(cams)
    db = [n for i, n in enumerate(names) if i % 3 != 1]
    queries = [n for i, n in enumerate(names) if i % 3 == 1]
    rec = _fountain_model(cams, db)
    assert _png_ok(viz.plot_map_topdown(rec, tmp_path / "map.png"))
    basis = viz.topdown_axes([cams[n][1] for n in db])
    cam_up = np.mean([-cams[n][1].rotation.matrix()[1] for n in db], axis=0)
    assert basis[2] @ cam_up / np.linalg.norm(cam_up) > 0.9  # upright photographs: up is up

    gt = {n: cams[n][1] for n in queries}
    est = {queries[0]: gt[queries[0]], queries[1]: rigid(gt[queries[1]].rotation.matrix(),
                                                         gt[queries[1]].translation + [0.3, 0, 0])}
    ev = evaluate(est, gt)
    assert _png_ok(viz.plot_query_map(query_outcomes(gt, est), tmp_path / "queries.png", model=rec))
    with pytest.raises(FuseLocError, match="needs queries with ground-truth poses"):
        viz.plot_query_map(query_outcomes(None, est), tmp_path / "x.png")
    with pytest.raises(FuseLocError, match="no posed images and no points"):
        viz.plot_map_topdown(pycolmap.Reconstruction(), tmp_path / "x.png")

    local_only = evaluate({queries[0]: rigid(gt[queries[0]].rotation.matrix(), gt[queries[0]].translation + [2, 0, 0])}, gt)
    out = viz.plot_error_cdf({"fuseloc": ev, "local-only": local_only, "hloc": evaluate(gt, gt)}, tmp_path / "cdf.png")
    assert _png_ok(out)
    with pytest.raises(FuseLocError, match="no evaluations"):
        viz.plot_error_cdf({}, tmp_path / "x.png")


# ---------------------------------------------------------------------------------- estimates against truth

def shifted(pose: pycolmap.Rigid3d, metres, turn_deg: float = 0.0) -> pycolmap.Rigid3d:
    """`pose` with its camera centre moved by `metres` `[3]` (world) and turned by `turn_deg`
    about its own optical axis."""
    R = Rotation.from_euler("z", turn_deg, degrees=True).as_matrix() @ pose.rotation.matrix()
    return rigid(R, -R @ (camera_center(pose) + np.asarray(metres, dtype=np.float64)))


def outcome_fixture(cams):
    """(map, ground truth, estimates, records) on fountain-P11's real cameras: every fourth image
    a query, one query for each kind of outcome: right (1 cm off), wrong by position (500 m off:
    far outside the scene), wrong by rotation only (turned 180 deg in place), refused by
    verification (its refused pose kept in the record), and no pose."""
    from fuseloc.core.results import LocalizationResult
    from fuseloc.pipeline.localize import pose_to_info

    names = sorted(cams)
    queries = names[1::2][:5]
    db = [n for n in names if n not in queries]
    gt = {n: cams[n][1] for n in queries}
    right, far, turned, refused, nothing = queries
    est = {right: shifted(gt[right], [0.01, 0, 0]), far: shifted(gt[far], [500.0, 0, 0]),
           turned: shifted(gt[turned], [0, 0, 0], 180.0)}
    records = [LocalizationResult(n, p, num_matches=300, num_inliers=120, score=0.9) for n, p in est.items()]
    refused_pose = shifted(gt[refused], [3.0, -1.0, 0])
    records.append(LocalizationResult(refused, None, num_matches=80, num_inliers=14, score=0.1,
                                      reason="verification: score 0.10 < 0.27",
                                      info={"verification": {"score": 0.1, "threshold": 0.27, "passed": False,
                                                             "pose": pose_to_info(refused_pose)}}))
    records.append(LocalizationResult(nothing, None, num_matches=5, reason="too few 2D-3D matches: 5 < 12"))
    return _fountain_model(cams, db), gt, est, records


def test_query_outcomes_kinds_and_errors(fountain):
    _, cams = fountain
    _, gt, est, records = outcome_fixture(cams)
    right, far, _, refused, _ = sorted(gt)
    o = query_outcomes(gt, est, records)
    assert o.names == tuple(sorted(gt)) and o.has_ground_truth
    assert o.kinds == ("right", "wrong", "wrong", "rejected", "no pose")
    assert o.translation_errors_m[:3] == pytest.approx([0.01, 500.0, 0.0], abs=1e-6)
    assert o.rotation_errors_deg[2] == pytest.approx(180.0) and np.isinf(o.translation_errors_m[3:]).all()
    assert np.allclose(o.estimated_centres[1], camera_center(gt[far]) + [500, 0, 0])
    assert np.isnan(o.estimated_centres[3:]).all()
    assert np.allclose(o.refused_centres[3], camera_center(gt[refused]) + [3, -1, 0])
    assert np.isnan(o.refused_centres[[0, 1, 2, 4]]).all()
    from fuseloc.pipeline.query_outcomes import refused_errors

    assert refused_errors(o)[3, 0] == pytest.approx(np.sqrt(10.0))
    assert o.scores[3] == pytest.approx(0.1) and np.isnan(o.scores[4]) and o.reasons[4].startswith("too few")
    # The records alone give the same estimates; without records, refused and no pose are one kind.
    assert query_outcomes(gt, None, records).kinds == o.kinds
    assert query_outcomes(gt, est).kinds == ("right", "wrong", "wrong", "no pose", "no pose")
    # Without ground truth: the estimates, unscored.
    bare = query_outcomes(None, est)
    assert bare.names == tuple(sorted(est)) and set(bare.kinds) == {"estimated"}
    assert np.isnan(bare.translation_errors_m).all() and not bare.has_ground_truth
    with pytest.raises(FuseLocError, match="not in the ground truth: 'elsewhere.jpg'"):
        query_outcomes(gt, {**est, "elsewhere.jpg": gt[right]})
    with pytest.raises(FuseLocError, match="more than once"):
        query_outcomes(gt, None, records + records[:1])


def test_clip_to_frame():
    lo, hi = np.array([0.0, 0.0]), np.array([10.0, 5.0])
    start = np.array([[5.0, 2.5], [5.0, 2.5], [1.0, 1.0], [2.0, 4.0]])
    end = np.array([[6.0, 3.0], [505.0, 2.5], [1.0, -99.0], [-8.0, 14.0]])
    got, clipped = viz.clip_to_frame(start, end, lo, hi)
    assert clipped.tolist() == [False, True, True, True]
    assert got.tolist() == [[6.0, 3.0], [10.0, 2.5], [1.0, 0.0], [1.0, 5.0]]


def test_scene_frame_holds_the_cameras_not_stray_points():
    rng = np.random.default_rng(0)
    cameras = np.c_[np.linspace(0, 40, 9), np.zeros(9)]  # a street, 40 m long
    facades = np.c_[rng.uniform(-5, 45, 970), rng.choice([-6.0, 6.0], 970) + rng.normal(0, 0.3, 970)]
    stray = rng.uniform(300, 600, size=(30, 2))  # 3 % of the points, far out (bad triangulations)
    lo, hi = viz.scene_frame(np.vstack([facades, stray]), cameras)
    assert (lo <= [0, -6]).all() and (hi >= [40, 6]).all()  # the cameras and the facades they see
    assert (hi - lo).max() < 60 and (hi - lo).min() >= 0.25 * (hi - lo).max()  # no stray point, street not a line
    # More stray points than the percentile drops: at most the cameras' extent beyond them.
    lo, hi = viz.scene_frame(np.vstack([facades, rng.uniform(300, 600, size=(200, 2))]), cameras)
    assert hi.max() < 40 + 40 + 0.06 * 100
    # In 3D the same rule; NaN rows (queries without ground truth) are ignored.
    lo3, hi3 = viz.scene_frame(np.c_[facades, rng.uniform(0, 10, 970)], np.vstack([np.c_[cameras, np.ones(9)],
                                                                                    np.full((1, 3), np.nan)]))
    assert lo3.shape == (3,) and (hi3 - lo3).max() < 60
    with pytest.raises(FuseLocError, match="nothing to frame"):
        viz.scene_frame(np.zeros((0, 2)), np.full((2, 2), np.nan))


def _legend_texts(fig) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


def test_query_map_draws_estimates_in_the_scene_frame(tmp_path, fountain):
    _, cams = fountain
    rec, gt, est, records = outcome_fixture(cams)
    right = min(gt)
    o = query_outcomes(gt, est, records)
    fig = viz.query_map_figure(o, model=rec)
    ax = fig.axes[0]
    # The frame is the scene's: the same as without the 500 m estimate, which lies far outside it.
    near = viz.query_map_figure(query_outcomes(gt, {right: est[right]}, records[:1]), model=rec).axes[0]
    assert ax.get_xlim() == near.get_xlim() and ax.get_ylim() == near.get_ylim()
    assert np.ptp(ax.get_xlim()) < 50 and np.ptp(ax.get_ylim()) < 50  # fountain-P11 is ~15 m across
    basis = viz.topdown_axes([im.cam_from_world() for im in rec.images.values()])
    far_xy = o.estimated_centres[1] @ basis[:2].T
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert not (x0 <= far_xy[0] <= x1 and y0 <= far_xy[1] <= y1)
    # Its arrow ends on the frame's edge, where its error is written.
    (label,) = [t for t in ax.texts if t.get_text() == "500 m"]
    ex, ey = label.xy
    assert min(abs(ex - x0), abs(ex - x1), abs(ey - y0), abs(ey - y1)) < 1e-6
    assert x0 - 1e-6 <= ex <= x1 + 1e-6 and y0 - 1e-6 <= ey <= y1 + 1e-6
    legend = _legend_texts(fig)
    for expected in ("true position (ground truth)", "arrow: from the true position to the estimate",
                     "estimate, right: within 5m/10°", "estimate, wrong: beyond 5m/10°",
                     "refused by verification: dashed to the refused pose", "no pose returned",
                     "database cameras (6; frusta seen from above)", "map points",
                     "estimate outside the frame: the arrow ends at the edge, its error written there"):
        assert expected in legend, (expected, legend)
    assert ax.get_title() == "3 localized / 1 right / 5 queries (2 wrong, 1 refused by verification, 1 no pose)"
    assert fig.get_suptitle().startswith("Query cameras seen from above: arrows run from each true position")
    colorbar = fig.axes[1]
    assert "position error" in colorbar.get_ylabel() and "[m]" in colorbar.get_ylabel()
    assert _png_ok(viz.plot_query_map(o, tmp_path / "map.png", model=rec))
    # Two methods side by side: one frame, one colour bar, each panel's own counts.
    local_only = query_outcomes(gt, {right: est[right]})
    fig = viz.query_map_figure({"local-only": local_only, "FuseLoc heavy": o}, model=rec)
    left, right_ax, colorbar = fig.axes
    assert left.get_xlim() == right_ax.get_xlim() == ax.get_xlim()
    assert left.get_title() == "local-only\n1 localized / 1 right / 5 queries (4 no pose)"
    assert right_ax.get_title().startswith("FuseLoc heavy\n3 localized")
    assert "refused by verification: dashed to the refused pose" in _legend_texts(fig)  # from the second panel
    # A 1 cm error draws no arrow (the estimate's dot covers it), so the legend names none.
    assert "arrow: from the true position to the estimate" not in _legend_texts(viz.query_map_figure(local_only))
    assert _png_ok(viz.plot_query_map({"local-only": local_only, "FuseLoc heavy": o}, tmp_path / "two.png", model=rec))
