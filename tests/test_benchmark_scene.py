"""The benchmark scene presets: queries placed where the database saw the city and kept only when
they see enough database-seen structure (by construction, checked against the depth the scene
writes); `small` unchanged by them; the depth-consistency rule itself; the bootstrap intervals
every benchmark table cell carries."""
from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from bench.common import bootstrap_interval
from fuseloc.pipeline.localizability import depth_consistent, localizable_share, visible_point_counts
from fuseloc.pipeline.scene import get_preset, make_scene, read_depth
from fuseloc.pipeline.scene.coverage import QUERY_RANGE, database_seen_points
from fuseloc.pipeline.scene.layout import build_city
from fuseloc.pipeline.scene.render import Intrinsics
from fuseloc.pipeline.scene.trajectories import database_poses, query_poses
from fuseloc.storage.poses import read_poses

#: the tiny city with benchmark queries: 3 poses that see at least 1500 database-seen points
TINY_BENCH = replace(get_preset("tiny"), name="tiny-bench", num_query_poses=3, query_placement="near-database",
                     min_seen_points=1500)


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene") / "tiny-bench"
    make_scene(out, TINY_BENCH, seed=0, workers=1)
    return out


def _poses_digest(poses) -> str:
    h = hashlib.sha256()
    for p in poses:
        h.update(p.name.encode() + np.round(np.concatenate([p.R.ravel(), p.t]), 6).tobytes())
    return h.hexdigest()[:16]


def test_small_renders_the_same_poses_and_city():
    """`small` keeps its city, database drive and query poses (the cached scenes in outputs/ and
    the benchmark tables rely on them); `small-bench` shares the city and the database."""
    small, bench = get_preset("small"), get_preset("small-bench")
    assert (small.query_placement, small.min_seen_points, small.num_query_poses) == ("off-path", 0, 24)
    assert replace(bench, name="small", num_query_poses=small.num_query_poses, conditions=small.conditions,
                   query_placement=small.query_placement, min_seen_points=small.min_seen_points) == small
    assert bench.num_query_poses >= 100 and set(bench.conditions) == {"day", "underexposed", "blur", "night"}
    layout = build_city(small, 0)
    db = database_poses(layout, small)
    # digests of the poses `small` rendered for seed 0 (outputs/city-small/queries_gt.txt agrees)
    assert (layout.num_quads, len(db)) == (485, 304)
    assert _poses_digest(db) == "168f346257e195bb"
    assert _poses_digest(query_poses(layout, small, 0)) == "cfc1e8eb47045751"
    assert _poses_digest(database_poses(build_city(bench, 0), bench)) == "168f346257e195bb"


def test_benchmark_queries_see_database_seen_structure(tiny_bench):
    """Every query pose of a benchmark preset holds at least min_seen_points database-seen points,
    depth-consistent in the full-resolution depth the scene wrote for it; the points are the ones
    the database poses give (deterministic); the poses stand where the database drove."""
    p = TINY_BENCH
    layout = build_city(p, 0)
    db = database_poses(layout, p)
    seen = np.load(tiny_bench / "seen_points.npy")
    np.testing.assert_allclose(seen, database_seen_points(layout, p, db).astype(np.float32))
    js = json.loads((tiny_bench / "scene.json").read_text())["query_placement"]
    assert js["min_seen_points"] == p.min_seen_points and js["num_seen_points"] == len(seen)

    gt = read_poses(tiny_bench / "queries_gt.txt")
    intr = Intrinsics.from_fov(p.width, p.height, p.fov_deg)
    names = sorted({n.split("/")[-1] for n in gt})
    assert len(names) == p.num_query_poses and len(gt) == p.num_query_poses * len(p.conditions)
    counts = {}
    for stem in names:
        pose = gt[f"query/day/{stem}"]
        assert gt[f"query/night/{stem}"].translation.tolist() == pose.translation.tolist()
        depth = read_depth(tiny_bench, f"query/day/{stem}")
        counts[stem] = int(depth_consistent(seen, pose.rotation.matrix(), pose.translation, intr.params, depth,
                                            max_range=QUERY_RANGE).sum())
        centre = -pose.rotation.matrix().T @ pose.translation
        nearest = min(np.linalg.norm(d.center[:2] - centre[:2]) for d in db)
        assert nearest <= p.db_step / 2 + 3.0  # along the drive, within 2.5 m of its lane
    assert counts == js["seen_counts"]
    assert min(counts.values()) >= p.min_seen_points
    assert localizable_share(counts, p.min_seen_points) == 1.0


def test_depth_consistency_rule(tiny_bench):
    """A point on the surface the query sees counts; the same point hidden behind that surface,
    behind the camera or outside the image does not."""
    p = TINY_BENCH
    gt = read_poses(tiny_bench / "queries_gt.txt")
    pose = gt["query/day/q0000.png"]
    R, t = pose.rotation.matrix(), pose.translation
    intr = Intrinsics.from_fov(p.width, p.height, p.fov_deg)
    depth = read_depth(tiny_bench, "query/day/q0000.png")
    v, u = np.nonzero(depth > 0)
    pick = np.linspace(0, len(u) - 1, 200).astype(int)
    u, v = u[pick], v[pick]
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u + 0.5 - intr.cx) / intr.fx * z, (v + 0.5 - intr.cy) / intr.fy * z, z], axis=1)
    on = (pc - t) @ R
    behind_wall = (pc * 1.2 - t) @ R
    behind_camera = (pc * np.array([1, 1, -1]) - t) @ R
    assert depth_consistent(on, R, t, intr.params, depth).all()
    assert not depth_consistent(behind_wall, R, t, intr.params, depth).any()
    assert not depth_consistent(behind_camera, R, t, intr.params, depth).any()
    outside = (np.array([[intr.width * 3.0, 0.0, 1.0]]) * 10.0 - t) @ R
    assert not depth_consistent(outside, R, t, intr.params, depth).any()
    counts = visible_point_counts(on, {"q0000.png": pose}, intr.params, lambda _: depth)
    assert counts == {"q0000.png": 200}


def test_bootstrap_interval_covers_shrinks_and_is_seeded():
    rng = np.random.default_rng(0)
    small = (rng.random(100) < 0.4).astype(float)
    large = (rng.random(2000) < 0.4).astype(float)
    lo, hi = bootstrap_interval(small)
    assert lo <= small.mean() <= hi and 0.15 < hi - lo < 0.22  # ~ 2 x 1.96 x sqrt(.34 x .66 / 100) = 0.19
    lo2, hi2 = bootstrap_interval(large)
    assert lo2 <= large.mean() <= hi2 and hi2 - lo2 < (hi - lo) / 3
    assert bootstrap_interval(small, seed=3) == bootstrap_interval(small, seed=3)
    assert bootstrap_interval(small, seed=3) != bootstrap_interval(small, seed=4)
    # four queries per pose that always agree are one draw, not four: the interval is wider
    clustered = np.repeat(small[:25], 4)
    lo3, hi3 = bootstrap_interval(clustered, clusters=np.repeat(np.arange(25), 4))
    lo4, hi4 = bootstrap_interval(clustered)
    assert hi3 - lo3 > 1.5 * (hi4 - lo4)
    # a ratio (precision): localized queries only
    hit = np.array([1, 1, 0, 0, 1, 0], float)
    loc = np.array([1, 1, 1, 0, 1, 0], float)
    lo5, hi5 = bootstrap_interval(hit * loc, loc)
    assert lo5 <= 0.75 <= hi5 <= 1.0
    assert all(np.isnan(bootstrap_interval(np.zeros(3), np.zeros(3))))
    with pytest.raises(ValueError):
        bootstrap_interval(np.zeros(3), np.zeros(4))


def test_benchmark_features_and_their_figure(tmp_path):
    """`--bench-feature` takes every registered feature at the sweep's budget, and the feature
    comparison's cells read back into the figure's bars (a PNG with one panel per method)."""
    from bench.fuseloc_benchmark import FEATURE, _parse_cell, bench_config, bench_feature, main, plot_features
    from fuseloc.pipeline.features import FEATURES

    assert bench_feature("default") is None and bench_feature("sift") == FEATURE
    for name in FEATURES:
        config = bench_config("fuseloc-heavy", bench_feature(name)).feature
        assert (config.name, config.max_keypoints, config.resize_max) == (name, 1024, 1024)
    with pytest.raises(SystemExit):
        main(["--datasets", "small-bench", "--bench-feature", "superpoint"])
    assert _parse_cell("45.2 [40.1, 50.3]") == (45.2, (40.1, 50.3))
    assert np.isnan(_parse_cell("n/a")[0])
    cells = [_parse_cell(c) for c in ("52.7 [43.6, 61.8]", "51.8 [42.7, 60.9]", "52.7 [43.6, 61.8]", "0.0 [0.0, 0.0]")]
    bars = {"local-only": {"sift-k1024-r1024": cells, "aliked-n16-k1024-r1024": cells[::-1]},
            "hloc, LightGlue": {"aliked-n16-k1024-r1024": cells}}
    png = plot_features(bars, tmp_path / "features.png", "small-bench")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
