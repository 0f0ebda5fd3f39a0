"""Fusion maths and the truncations (small arrays; the codebook tests use real features)."""
from __future__ import annotations

import numpy as np
import pytest

from fuseloc.core.errors import FuseLocError, ShapeError, UnknownNameError
from fuseloc.pipeline.fusion import (
    FUSION_PRESETS,
    Fuser,
    FusionConfig,
    NotFittedTruncationError,
    Truncation,
    TruncationConfig,
    fuse,
    make_truncation,
)

G, D = 96, 16
TRUNCATIONS = ["random-0", "random-7", "first", "center", "last", "gaussian", "pca", "pcaw"]


def unit_rows(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


@pytest.fixture
def data():
    rng = np.random.default_rng(42)
    local = unit_rows(rng.standard_normal((10, D))).astype(np.float32)
    glob = unit_rows(rng.standard_normal(G)).astype(np.float32)
    db = unit_rows(rng.standard_normal((40, G))).astype(np.float32)
    return local, glob, db


def made(name, db, **kw):
    return make_truncation(TruncationConfig(name, **kw), G, D).fit(db)


# ----------------------------------------------------------------------------- fuse


def test_lambda_one_is_local_exactly(data):
    local, glob, _ = data
    g = made("random-0", None).apply(glob)
    out = fuse(local, g, FusionConfig(lambda_=1.0))
    assert out.dtype == np.float32 and out.shape == local.shape
    assert np.array_equal(out, local)


def test_lambda_zero_is_truncated_global_exactly(data):
    local, glob, _ = data
    g = made("random-0", None).apply(glob)
    out = fuse(local, g, FusionConfig(lambda_=0.0))
    assert np.array_equal(out, np.broadcast_to(g, local.shape))


def test_formula_and_linearity(data):
    local, glob, _ = data
    g = made("first", None).apply(glob)
    for lam in (0.1, 0.3, 0.5, 0.9):
        out = fuse(local, g, FusionConfig(lambda_=lam))
        np.testing.assert_allclose(out, lam * local.astype(np.float64) + (1 - lam) * g, atol=1e-6)
    # linear in (local, global) jointly: fuse(a x1 + b x2) = a fuse(x1) + b fuse(x2) for a + b = 1
    rng = np.random.default_rng(0)
    l2, g2 = rng.standard_normal(local.shape).astype(np.float32), rng.standard_normal(D).astype(np.float32)
    cfg = FusionConfig(lambda_=0.3)
    mix = fuse(0.25 * local + 0.75 * l2, 0.25 * g + 0.75 * g2, cfg)
    np.testing.assert_allclose(mix, 0.25 * fuse(local, g, cfg) + 0.75 * fuse(l2, g2, cfg), atol=1e-6)


def test_per_row_globals(data):
    local, glob, db = data
    t = made("random-0", None)
    rows = t.apply(db[: len(local)])  # [N x D]: one (different) global per observation
    out = fuse(local, rows, FusionConfig(lambda_=0.4))
    for k in range(len(local)):
        np.testing.assert_allclose(out[k], fuse(local[k : k + 1], rows[k], FusionConfig(lambda_=0.4))[0])


def test_normalisation_options(data):
    local, glob, _ = data
    scaled_local = 3.0 * local
    g = made("random-0", None).apply(glob)
    # the DESIGN.md observation: a truncated unit-norm global has norm ~ sqrt(D / G)
    assert 0.5 * np.sqrt(D / G) < np.linalg.norm(g) < 2 * np.sqrt(D / G)
    gu = g / np.linalg.norm(g)
    lam = 0.5

    none = fuse(scaled_local, g, FusionConfig(lambda_=lam))
    np.testing.assert_allclose(none, lam * scaled_local + (1 - lam) * g, atol=1e-6)

    unit = fuse(scaled_local, g, FusionConfig(lambda_=lam, global_scale="unit"))
    np.testing.assert_allclose(unit, lam * scaled_local + (1 - lam) * gu, atol=1e-6)

    before = fuse(scaled_local, g, FusionConfig(lambda_=lam, normalize="before"))
    np.testing.assert_allclose(before, lam * local + (1 - lam) * gu, atol=1e-6)

    after = fuse(scaled_local, g, FusionConfig(lambda_=lam, normalize="after"))
    np.testing.assert_allclose(after, unit_rows(none), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(after, axis=1), 1.0, atol=1e-6)

    both = fuse(scaled_local, g, FusionConfig(lambda_=lam, normalize="both"))
    np.testing.assert_allclose(both, unit_rows(before), atol=1e-6)

    # zero rows stay zero instead of turning into NaN
    z = fuse(np.zeros((2, D), np.float32), np.zeros(D, np.float32), FusionConfig(normalize="both"))
    assert np.array_equal(z, np.zeros((2, D)))


def test_fuse_shape_and_value_errors(data):
    local, glob, _ = data
    g = made("first", None).apply(glob)
    with pytest.raises(ShapeError, match="truncated global"):
        fuse(local, g[:-1], FusionConfig())
    with pytest.raises(ShapeError, match="truncated global"):
        fuse(local, np.zeros((3, D)), FusionConfig())
    with pytest.raises(ShapeError, match="local descriptors"):
        fuse(local[0], g, FusionConfig())
    bad = g.copy()
    bad[3] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        fuse(local, bad, FusionConfig())
    assert fuse(np.zeros((0, D), np.float32), g, FusionConfig()).shape == (0, D)


def test_config_validation_and_round_trip():
    with pytest.raises(FuseLocError, match="lambda_"):
        FusionConfig(lambda_=1.5)
    with pytest.raises(UnknownNameError):
        FusionConfig(normalize="sometimes")
    with pytest.raises(UnknownNameError):
        FusionConfig(global_scale="double")
    with pytest.raises(UnknownNameError, match="truncation"):
        TruncationConfig("middle")
    with pytest.raises(FuseLocError, match="seed"):
        TruncationConfig("random-3", seed=4)
    assert TruncationConfig("random", seed=5).tag == "random-5"
    assert TruncationConfig("random-5").effective_seed == 5
    for cfg in FUSION_PRESETS.values():
        assert FusionConfig.from_dict(cfg.to_dict()) == cfg
    assert FUSION_PRESETS["vanilla"].lambda_ == 1.0
    assert FusionConfig(lambda_=0.3, global_scale="unit").tag == "fuse-l0.3-random-0-gunit"


# ----------------------------------------------------------------------------- truncations


@pytest.mark.parametrize("name", TRUNCATIONS)
def test_truncation_shape_determinism_and_state(name, data):
    local, glob, db = data
    a, b = made(name, db), made(name, db)
    out = a.apply(glob)
    assert out.shape == (D,) and out.dtype == np.float32
    assert a.apply(db).shape == (len(db), D)
    assert a.apply(db.reshape(4, 10, G)).shape == (4, 10, D)
    assert np.array_equal(out, b.apply(glob)), "same config and data, same transform"
    # the stored state (plain arrays only) rebuilds exactly the same transform
    state = a.state()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in state.values())
    np.savez(buf := __import__("io").BytesIO(), **state)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        restored = Truncation.from_state({k: z[k] for k in z.files})
    assert restored.name == a.name and np.array_equal(restored.apply(db), a.apply(db))
    with pytest.raises(ShapeError, match=f"expects dimension {G}"):
        a.apply(glob[:-1])


def test_index_ranges():
    g = np.arange(G, dtype=np.float32)
    cfg = lambda n: make_truncation(TruncationConfig(n), G, D)  # noqa: E731
    assert np.array_equal(cfg("first").apply(g), np.arange(D))
    assert np.array_equal(cfg("last").apply(g), np.arange(G - D, G))
    start = (G - D) // 2
    assert np.array_equal(cfg("center").apply(g), np.arange(start, start + D))
    # odd remainder: centred to within one entry
    c = make_truncation(TruncationConfig("center"), 11, 4).apply(np.arange(11.0))
    assert np.array_equal(c, [3, 4, 5, 6])


def test_random_is_a_seeded_subset():
    g = np.arange(G, dtype=np.float32)
    r0 = make_truncation(TruncationConfig("random-0"), G, D).apply(g)
    assert len(set(r0.tolist())) == D and set(r0.tolist()) <= set(range(G))
    assert not np.array_equal(np.sort(r0), np.arange(D)), "not just the first entries"
    same = make_truncation(TruncationConfig("random", seed=0), G, D).apply(g)
    other = make_truncation(TruncationConfig("random-1"), G, D).apply(g)
    assert np.array_equal(r0, same) and not np.array_equal(r0, other)


def test_gaussian_is_seeded_and_scaled(data):
    _, _, db = data
    g0 = make_truncation(TruncationConfig("gaussian"), G, D)
    g1 = make_truncation(TruncationConfig("gaussian", seed=1), G, D)
    assert not np.allclose(g0.apply(db), g1.apply(db))
    # entries N(0, 1/D): squared norms are preserved on average
    big = make_truncation(TruncationConfig("gaussian"), 2048, 256)
    x = unit_rows(np.random.default_rng(3).standard_normal((200, 2048))).astype(np.float32)
    assert abs(np.mean(np.sum(big.apply(x) ** 2, axis=1)) - 1.0) < 0.05
    # gaussian may map up; index truncations may not
    assert make_truncation(TruncationConfig("gaussian"), 8, 16).apply(np.ones(8)).shape == (16,)
    with pytest.raises(ShapeError, match="D <= G"):
        make_truncation(TruncationConfig("first"), 8, 16)


def test_pca_fit(data):
    _, _, db = data
    pca = make_truncation(TruncationConfig("pca"), G, D)
    assert pca.needs_fit
    with pytest.raises(NotFittedTruncationError):
        pca.apply(db)
    pca.fit(db)
    proj = pca.apply(db)
    # orthonormal components, centred projections with decreasing variance
    np.testing.assert_allclose(pca.matrix.T @ pca.matrix, np.eye(D), atol=1e-5)
    np.testing.assert_allclose(proj.mean(axis=0), 0, atol=1e-5)
    var = proj.var(axis=0)
    assert np.all(np.diff(var) <= 1e-6)
    # matches the variance an SVD of the centred data explains
    s = np.linalg.svd(db - db.mean(0), compute_uv=False)
    np.testing.assert_allclose(var, (s[:D] ** 2) / len(db), rtol=1e-4)
    # M > G takes the covariance path; same subspace as the SVD
    many = unit_rows(np.random.default_rng(5).standard_normal((200, 24))).astype(np.float32)
    p_cov = make_truncation(TruncationConfig("pca"), 24, 4).fit(many)
    _, _, vt = np.linalg.svd(many - many.mean(0), full_matrices=False)
    np.testing.assert_allclose(np.abs(p_cov.matrix.T @ vt[:4].T), np.eye(4), atol=1e-4)


def test_pcaw_whitens_the_pca_directions(data):
    """`pcaw` (the default's truncation): the directions of `pca`, each output entry of the
    database at one variance 1/D, so a database descriptor keeps a norm of about 1 and no
    direction dominates the distance; the stored state gives the same transform back."""
    _, glob, db = data
    pca, pcaw = made("pca", db), made("pcaw", db)
    assert pcaw.needs_fit
    np.testing.assert_allclose(pcaw.apply(db).var(axis=0), np.full(D, 1 / D), rtol=1e-4)
    assert np.mean(np.linalg.norm(pcaw.apply(db), axis=1) ** 2) == pytest.approx(1.0, rel=1e-4)
    # the same directions, rescaled: cosine 1 column by column
    cols = pca.matrix / np.linalg.norm(pca.matrix, axis=0), pcaw.matrix / np.linalg.norm(pcaw.matrix, axis=0)
    np.testing.assert_allclose(np.sum(cols[0] * cols[1], axis=0), 1.0, atol=1e-5)
    again = Truncation.from_state(pcaw.state())
    assert again.name == "pcaw" and np.array_equal(again.apply(glob), pcaw.apply(glob))


def test_pcaw_does_not_blow_up_a_direction_of_almost_no_variance(data):
    """Two near-identical database descriptors leave a direction with almost no variance;
    whitening it fully would multiply whatever a query has along it by ~10^5."""
    from fuseloc.pipeline.fusion import PCAW_MIN_STD

    _, glob, db = data
    db = db[:6].copy()
    # ~1e-3 of the spread apart: a 5th direction of variance, its deviation ~1e-3 of the first's
    db[5] = db[4] + 1e-4 * np.random.default_rng(0).standard_normal(G).astype(np.float32)
    pcaw = made("pcaw", db)
    col = np.linalg.norm(pcaw.matrix[:, :5], axis=0)  # 1 / (deviation x sqrt(D)) per direction
    assert np.all(col > 0)
    # floored: the weakest direction weighs at most 1 / PCAW_MIN_STD times the strongest
    assert col.max() <= col.min() / PCAW_MIN_STD * (1 + 1e-4)
    assert col.max() >= 0.99 * col.min() / PCAW_MIN_STD  # ...and the floor is what bounds it
    assert np.all(np.isfinite(pcaw.apply(glob)))


def test_pca_with_fewer_descriptors_than_dimensions(data, caplog):
    _, _, db = data
    pca = make_truncation(TruncationConfig("pca"), G, D).fit(db[:5])
    out = pca.apply(db)
    assert np.all(out[:, 4:] == 0) and np.all(np.any(out[:, :4] != 0, axis=0))
    assert "directions of variance" in caplog.text
    with pytest.raises(ShapeError, match="at least 2"):
        make_truncation(TruncationConfig("pca"), G, D).fit(db[:1])


def test_fuser_truncates_then_fuses(data):
    local, glob, db = data
    t = made("random-0", db)
    cfg = FusionConfig(lambda_=0.3, global_scale="unit")
    f = Fuser(cfg, t)
    assert np.array_equal(f(local, glob), fuse(local, t.apply(glob), cfg))
    with pytest.raises(ShapeError, match="dimension"):
        f(np.zeros((3, D + 1), np.float32), glob)
    nan = glob.copy()
    nan[0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        f(local, nan)


def test_the_default_fusion_is_not_the_inert_formula():
    """The paper's literal formula gives our 8192-D VLAD truncated to 128 a global term of ~0.125
    of the local one (it barely changes matching, docs/ablation.md); every default preset must
    give the global part real weight, and the codebook records it."""
    from fuseloc.jobs.build.config import BuildConfig
    from fuseloc.jobs.localize_set import PIPELINE_PRESETS
    from fuseloc.pipeline.fusion import DEFAULT_FUSION, FUSION_PRESETS, effective_global_weight

    floor = 0.3
    assert effective_global_weight(FUSION_PRESETS["paper"], 8192, 128) == pytest.approx(0.125)
    assert effective_global_weight(DEFAULT_FUSION, 8192, 128) == pytest.approx(0.3 / 0.7)
    assert effective_global_weight(FUSION_PRESETS["vanilla"], 8192, 128) == 0.0
    defaults = [BuildConfig().fusion] + [c.fusion for n, c in PIPELINE_PRESETS.items()
                                          if n.startswith("fuseloc-") and not n.endswith("-paper")]
    assert all(effective_global_weight(f, 8192, 128) >= floor for f in defaults)


def test_codebook_meta_records_the_effective_global_weight():
    from fuseloc.pipeline.codebook import codebook_meta
    from fuseloc.pipeline.fusion import DEFAULT_FUSION

    state = {"name": np.array(DEFAULT_FUSION.truncation.name), "in_dim": np.array(8192), "out_dim": np.array(128)}
    meta = codebook_meta(DEFAULT_FUSION, state, None, None)
    assert meta["effective_global_weight"] == pytest.approx(0.3 / 0.7)
