"""Global descriptors: the offline extractors on real Strecha photographs, the fitted-state
round trip, retrieval, and the loading paths of the published-model adapters.

Published place-recognition weights (MegaLoc, EigenPlaces, SALAD, NetVLAD) cannot be fetched
here: the hub and checkpoint tests use a local hub directory and a saved random state dict, and
test loading, not accuracy.
"""
from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch
from conftest import STRECHA_SCENES
from PIL import Image

from fuseloc.core.errors import FormatError, FuseLocError, ShapeError, UnknownNameError
from fuseloc.core.features import LocalFeatures
from fuseloc.pipeline.features.resize import resize_max_side
from fuseloc.pipeline.global_features import (
    GlobalConfig,
    NotFittedError,
    get_global_extractor,
    global_config,
    nearest_database_images,
)
from fuseloc.pipeline.global_features.checkpoint import build_netvlad
from fuseloc.pipeline.global_features.retrieval import pose_neighbours, recall_at_k
from fuseloc.storage.strecha import scene_cameras

SIZE = 320  # network input (longest side): small, the CPU is shared


def load_small(path, size: int = SIZE) -> np.ndarray:
    """A Strecha JPEG decoded at reduced size (JPEG DCT scaling), `[h x w x 3]` uint8."""
    with Image.open(path) as im:
        im.draft("RGB", (size, size))
        im = im.convert("RGB")
        im.thumbnail((size, size), Image.Resampling.BILINEAR)
        return np.asarray(im)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def strecha_set(strecha_root):
    """All three scenes: images, scene ids, centres `[N x 3]`, viewing axes `[N x 3]`, query mask."""
    images, scene, centres, axes, query = [], [], [], [], []
    for s, sc in enumerate(STRECHA_SCENES):
        for i, (name, cam) in enumerate(scene_cameras(strecha_root / sc)):
            images.append(load_small(strecha_root / sc / "images" / name))
            scene.append(s)
            centres.append(cam.C)
            axes.append(cam.R[:, 2])
            query.append(i % 3 == 1)
    return images, np.array(scene), np.array(centres), np.array(axes), np.array(query)


@pytest.fixture(scope="module")
def gem():
    return get_global_extractor(global_config("gem-aliked-rmac", resize_max=SIZE))


@pytest.fixture(scope="module")
def gem_descs(strecha_set, gem):
    """`[N x 128]` descriptors of every image of `strecha_set`."""
    return np.stack([gem.extract(im) for im in strecha_set[0]])


@pytest.fixture(scope="module")
def local_features(strecha_set):
    """SIFT local features (cheap on a shared CPU; VLAD does not care which) of 5 database
    images of fountain-P11 and Herz-Jesus-P25."""
    from fuseloc.core.features import FeatureConfig
    from fuseloc.pipeline.features.registry import get_extractor

    images, scene, _, _, query = strecha_set
    ids = [i for i in range(len(images)) if not query[i] and scene[i] in (0, 2)][::4][:5]
    ex = get_extractor(FeatureConfig("sift", max_keypoints=512, resize_max=SIZE))
    return [images[i] for i in ids], [ex.extract(images[i]) for i in ids]


def check_descriptor(g: np.ndarray, dim: int) -> None:
    assert g.shape == (dim,) and g.dtype == np.float32
    assert np.all(np.isfinite(g))
    assert abs(np.linalg.norm(g) - 1.0) < 1e-5


@pytest.mark.parametrize("preset", ["gem-aliked-rmac", "gem-xfeat"])
def test_dense_gem_shape_norm_deterministic(strecha_set, preset, gem, gem_descs):
    ex = gem if preset == "gem-aliked-rmac" else get_global_extractor(global_config(preset, resize_max=SIZE))
    image = strecha_set[0][0]
    g = ex.extract(image)
    check_descriptor(g, ex.dim)
    assert ex.dim == (128 if preset.startswith("gem-aliked") else 64)
    if ex is gem:
        assert np.array_equal(g, gem_descs[0])
        assert float(g @ gem_descs[-1]) < 0.999  # a different place gives a different descriptor
    else:
        assert np.array_equal(g, ex.extract(image))


def test_vlad_state_round_trip_through_npz(local_features, tmp_path):
    images, feats = local_features
    config = GlobalConfig(name="vlad", num_clusters=16, local="sift", resize_max=SIZE, local_max_keypoints=512)
    vlad = get_global_extractor(config)
    assert vlad.dim == 16 * 128  # known before fitting: K x the local feature's dimension
    with pytest.raises(NotFittedError):
        vlad.extract(images[0], feats[0])
    vlad.fit(local=feats[:4])
    assert vlad.dim == 16 * 128
    g = vlad.extract(images[4], feats[4])
    check_descriptor(g, vlad.dim)
    assert np.array_equal(g, vlad.extract(images[4], feats[4]))
    # without `local` it computes the same local features itself
    assert np.allclose(vlad.extract(images[4]), g, atol=1e-5)

    np.savez(tmp_path / "global_state.npz", **vlad.state())
    with np.load(tmp_path / "global_state.npz", allow_pickle=False) as z:
        state = dict(z)
    assert all(a.dtype != object for a in state.values())
    back = get_global_extractor(config, state=state)
    assert np.array_equal(back.extract(images[4], feats[4]), g)
    # refitting with the same seed gives the same vocabulary
    again = get_global_extractor(config).fit(local=feats[:4])
    assert np.array_equal(again.state()["vlad_centroids"], state["vlad_centroids"])
    # a state for another vocabulary size is refused
    with pytest.raises(ShapeError, match="vlad_centroids"):
        get_global_extractor(config.replace(num_clusters=8), state=state)
    with pytest.raises(ShapeError, match="lacks vlad_centroids"):
        get_global_extractor(config, state={})

    # with PCA-whitening fitted on the database VLADs: the PCA arrays travel in the state too
    pca = get_global_extractor(config.replace(pca_dim=3)).fit(local=feats[:4])
    assert pca.dim == 3 and set(pca.state()) == {"vlad_centroids", "pca_mean", "pca_proj"}
    gp = pca.extract(images[4], feats[4])
    check_descriptor(gp, 3)
    assert np.array_equal(get_global_extractor(config.replace(pca_dim=3), state=pca.state()).extract(images[4], feats[4]), gp)
    with pytest.raises(ShapeError, match="pca_mean"):
        get_global_extractor(config.replace(pca_dim=3), state=state)

    # multi-vocabulary: two vocabularies (seeds 0 and 1), VLADs concatenated
    multi = get_global_extractor(config.replace(num_vocabularies=2)).fit(local=feats[:4])
    assert multi.dim == 2 * 16 * 128 and multi.state()["vlad_centroids"].shape == (32, 128)
    g2 = multi.extract(images[4], feats[4])
    check_descriptor(g2, multi.dim)
    assert np.allclose(g2[: 16 * 128] * np.sqrt(2), g, atol=1e-6)  # the first is the seed-0 VLAD


def test_vlad_edge_cases(local_features):
    _, feats = local_features
    vlad = get_global_extractor(GlobalConfig(name="vlad", num_clusters=16)).fit(local=feats[:2])
    empty = LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32), (10, 10))
    check_descriptor(vlad.extract(np.zeros((10, 10, 3), np.uint8), empty), vlad.dim)
    wrong_dim = LocalFeatures(np.zeros((3, 2), np.float32), np.ones((3, 64), np.float32), np.zeros(3, np.float32), (10, 10))
    with pytest.raises(ShapeError, match="local descriptors"):
        vlad.extract(np.zeros((10, 10, 3), np.uint8), wrong_dim)
    with pytest.raises(ShapeError, match="clusters need"):
        get_global_extractor(GlobalConfig(name="vlad", num_clusters=10_000)).fit(local=feats[:1])


def test_gem_pca_whitening_state(strecha_set, tmp_path):
    images = strecha_set[0][:4]
    config = global_config("gem-aliked-rmac", resize_max=128, pca_dim=2)  # tiny: the fit is what is tested
    ex = get_global_extractor(config)
    with pytest.raises(NotFittedError):
        ex.extract(images[0])
    ex.fit(images[:3])
    g = ex.extract(images[3])
    check_descriptor(g, 2)
    np.savez(tmp_path / "s.npz", **ex.state())
    with np.load(tmp_path / "s.npz", allow_pickle=False) as z:
        back = get_global_extractor(config, state=dict(z))
    assert np.array_equal(back.extract(images[3]), g)


def test_retrieval_finds_a_pose_neighbour(strecha_set, gem_descs):
    """All three scenes in one database (i % 3 == 1 queries): the top-1 database image is from
    the query's scene and among its 3 nearest cameras (viewing angle < 45 deg) for most queries."""
    images, scene, centres, axes, query = strecha_set
    db = np.flatnonzero(~query)
    qs = np.flatnonzero(query)
    descs = gem_descs
    idx, sims = nearest_database_images(descs[qs], descs[db], k=5)
    assert idx.shape == (len(qs), 5) and sims.shape == (len(qs), 5)
    assert np.all(np.diff(sims, axis=1) <= 1e-6)  # best first
    ranked = db[idx]
    correct = pose_neighbours(centres, axes, scene, qs, db, n=3)
    r = recall_at_k(ranked, correct)
    assert r[1] >= 0.8, r  # measured 0.93 (14 of 15) at this size; bench/retrieval.py: 1.0 at 640 px
    assert np.mean(scene[ranked[:, 0]] == scene[qs]) >= 0.9


def test_nearest_database_images_errors():
    db = np.eye(4, dtype=np.float32)
    idx, sims = nearest_database_images(db[[2]], db, k=10)  # k capped at M
    assert idx.shape == (1, 4) and idx[0, 0] == 2 and sims[0, 0] == pytest.approx(1.0)
    with pytest.raises(ShapeError, match="query descriptors"):
        nearest_database_images(np.ones((1, 3), np.float32), db, 1)
    with pytest.raises(ShapeError, match="database"):
        nearest_database_images(db, np.zeros((0, 4), np.float32), 1)
    with pytest.raises(ShapeError, match="NaN"):
        nearest_database_images(np.full((1, 4), np.nan, np.float32), db, 1)


HUBCONF = textwrap.dedent('''
    dependencies = ["torch"]
    import torch


    class TinyVPR(torch.nn.Module):
        """Records the input it saw; GeM-like pooled conv features, fc_output_dim-D."""

        def __init__(self, fc_output_dim):
            super().__init__()
            torch.manual_seed(0)
            self.conv = torch.nn.Conv2d(3, 16, 3, stride=2)
            self.fc = torch.nn.Linear(16, fc_output_dim)
            self.seen = None

        def forward(self, x):
            self.seen = x.detach().clone()
            return self.fc(self.conv(x).relu().mean(dim=(2, 3)))


    def get_trained_model(backbone="ResNet50", fc_output_dim=32):
        assert backbone == "ResNet18", backbone
        return TinyVPR(fc_output_dim)
''')


def test_hub_adapter_loads_a_local_hub_directory(tmp_path, strecha_set, monkeypatch):
    """Tests the torch.hub loading path and the input handling, not accuracy: the operator's
    local copy of the published eigenplaces repo (FUSELOC_HUB_DIRS, as on an air-gapped cluster)
    has an entry point returning a random tiny model (no published weights can be fetched)."""
    (tmp_path / "hubconf.py").write_text(HUBCONF)
    monkeypatch.setenv("FUSELOC_HUB_DIRS", f"eigenplaces={tmp_path}")
    config = global_config("eigenplaces", hub_kwargs=(("backbone", "ResNet18"), ("fc_output_dim", 24)),
                           resize=(98, 154), resize_multiple=14)
    assert (config.hub_repo, config.hub_source) == ("gmberton/eigenplaces", "github")  # names the published model
    ex = get_global_extractor(config)
    assert ex.dim == 24
    image = strecha_set[0][0]
    g = ex.extract(image)
    check_descriptor(g, 24)
    assert np.array_equal(g, ex.extract(image))
    seen = ex.model.seen
    assert tuple(seen.shape) == (1, 3, 98, 154)
    # ImageNet normalisation: the network input's per-channel mean is (pixel mean - mean) / std
    expected = (image.reshape(-1, 3).mean(0) / 255.0 - np.array(config.mean)) / np.array(config.std)
    assert np.allclose(seen.mean(dim=(0, 2, 3)).numpy(), expected, atol=0.05)

    with pytest.raises(FuseLocError, match="nope"):
        get_global_extractor(config.replace(hub_entry="nope"))
    with pytest.raises(FuseLocError, match="hub_repo"):
        get_global_extractor(GlobalConfig(name="hub"))


def test_published_presets_carry_their_documented_inputs():
    from fuseloc.pipeline.global_features.hub import PUBLISHED_HUB_MODELS, published_model

    for name, repo, entry in [("megaloc", "gmberton/MegaLoc", "get_trained_model"),
                              ("eigenplaces", "gmberton/eigenplaces", "get_trained_model"),
                              ("salad", "serizba/salad", "dinov2_salad")]:
        c = global_config(name)
        assert (c.name, c.hub_repo, c.hub_entry, c.hub_source) == ("hub", repo, entry, "github")
        assert published_model(c) is PUBLISHED_HUB_MODELS[name]  # every preset is on the allow-list
        assert c.mean == (0.485, 0.456, 0.406) and c.std == (0.229, 0.224, 0.225)
    assert global_config("megaloc").resize == (322, 322) == global_config("salad").resize
    assert dict(global_config("eigenplaces").hub_kwargs) == {"backbone": "ResNet50", "fc_output_dim": 2048}


def test_netvlad_checkpoint_adapter(tmp_path, strecha_set):
    """Tests the checkpoint loading path, not accuracy: a random NetVLAD state dict saved here."""
    config = global_config("netvlad-aliked", num_clusters=8, resize_max=SIZE // 2)
    torch.manual_seed(0)
    model = build_netvlad(config)
    torch.save(model.state_dict(), tmp_path / "netvlad.pth")
    ex = get_global_extractor(config.replace(weights=str(tmp_path / "netvlad.pth")))
    assert ex.dim == 8 * 128
    g = ex.extract(strecha_set[0][0])
    check_descriptor(g, ex.dim)
    small, _ = resize_max_side(strecha_set[0][0], SIZE // 2)
    x = torch.from_numpy(np.array(small)).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():  # the same weights: the same descriptor as the module saved
        ref = model.eval()(x)[0].numpy()
    assert np.allclose(g, ref, atol=1e-5)

    # Lightning-style {"state_dict": {"module.<key>": ...}} loads too
    torch.save({"state_dict": {"module." + k: v for k, v in model.state_dict().items()}}, tmp_path / "wrapped.ckpt")
    assert np.allclose(get_global_extractor(config.replace(weights=str(tmp_path / "wrapped.ckpt"))).extract(strecha_set[0][0]), g, atol=1e-5)

    bad = dict(model.state_dict())
    bad.pop("pool.centroids")
    bad["pool.extra"] = torch.zeros(1)
    bad["pool.conv.weight"] = torch.zeros(4, 128, 1, 1)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(FormatError, match=r"bad\.pth.*missing keys: pool\.centroids.*unexpected keys: pool\.extra.*shape mismatches: pool\.conv\.weight"):
        get_global_extractor(config.replace(weights=str(tmp_path / "bad.pth")))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="junk.pth"):
        get_global_extractor(config.replace(weights=str(tmp_path / "junk.pth")))
    with pytest.raises(FuseLocError, match="weights"):
        get_global_extractor(config)
    with pytest.raises(FuseLocError, match="does not exist"):
        get_global_extractor(config.replace(weights=str(tmp_path / "absent.pth")))


def test_unknown_names():
    with pytest.raises(UnknownNameError, match="unknown global descriptor 'nope'.*vlad"):
        get_global_extractor(GlobalConfig(name="nope"))
    with pytest.raises(UnknownNameError, match="preset"):
        global_config("nope")
    with pytest.raises(UnknownNameError, match="backbone"):
        get_global_extractor(GlobalConfig(name="gem", backbone="resnet50"))
    with pytest.raises(UnknownNameError, match="layer"):
        get_global_extractor(GlobalConfig(name="gem", layer="block9"))
    gem = get_global_extractor(GlobalConfig(name="gem"))
    with pytest.raises(ShapeError, match="uint8"):
        gem.extract(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(ShapeError, match="smaller than 32"):
        gem.extract(np.zeros((20, 40, 3), np.uint8))
