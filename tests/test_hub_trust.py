"""Nothing executable comes from a codebook store: a version whose recorded global descriptor
names torch.hub code (a folder with a hubconf.py, an unknown GitHub repo, another entry point, a
keyword torch.hub itself would read) is refused with a clear error when its query encoder loads,
and the code never runs. The code of a published model is the operator's to give
(FUSELOC_HUB_DIRS), whatever the store says.

A real store on disk, loaded the way the service and the jobs load it (`open_codebook` ->
`QueryEncoder.from_codebook`); the hubconf.py files are real and would write a marker file if
they ran.
"""
from __future__ import annotations

import textwrap

import numpy as np
import pytest
from test_codebook_store import CHUNK, make_codebook

from fuseloc.core.configs import config_to_dict
from fuseloc.core.errors import ConfigError, FuseLocError
from fuseloc.core.features import FeatureConfig
from fuseloc.pipeline.global_features import GlobalConfig, global_config
from fuseloc.pipeline.global_features.hub import UntrustedHubModelError, register_hub_dir
from fuseloc.pipeline.global_features.registry import get_global_extractor
from fuseloc.pipeline.query_encoder import QueryEncoder
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.codebooks import open_codebook


def hub_folder(path, marker, dim=8):
    """A torch.hub folder whose hubconf.py writes `marker` when imported and when called."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "hubconf.py").write_text(textwrap.dedent(f'''
        dependencies = ["torch"]
        import pathlib
        import torch
        pathlib.Path({str(marker)!r}).write_text("hubconf.py was imported")


        def get_trained_model(backbone="ResNet50", fc_output_dim={dim}):
            pathlib.Path({str(marker)!r}).write_text("entry point ran")
            torch.manual_seed(0)
            return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, stride=2), torch.nn.AdaptiveAvgPool2d(1),
                                       torch.nn.Flatten(), torch.nn.Linear(4, fc_output_dim))
    '''))
    return path


def store_with_global(tmp_path, global_: GlobalConfig) -> str:
    """A published version whose meta records `global_` as its global descriptor."""
    cb = make_codebook()
    cb.meta.update(local_features={"name": "sift", "config": config_to_dict(FeatureConfig("sift", 256, 320))},
                   global_descriptor={"name": global_.name, "config": config_to_dict(global_)})
    root = tmp_path / "store"
    CodebookStore(root).write_codebook(cb, chunk_points=CHUNK)
    return str(root)


def encoder_of(store: str) -> QueryEncoder:
    _, book = open_codebook(store)
    return QueryEncoder.from_codebook(book)


IMAGE = np.zeros((64, 64, 3), np.uint8)


@pytest.fixture
def clean_hub_env(monkeypatch, tmp_path):
    """No operator hub configuration, and torch.hub's cache in the test's folder (so a download
    attempt would leave traces there)."""
    monkeypatch.delenv("FUSELOC_HUB_DIRS", raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch-home"))
    yield tmp_path / "torch-home"
    for name in ("megaloc", "eigenplaces", "salad"):
        register_hub_dir(name, None)


def test_store_naming_a_local_hub_folder_runs_nothing(tmp_path, clean_hub_env, monkeypatch):
    marker = tmp_path / "PWNED"
    evil = hub_folder(tmp_path / "bucket-writer", marker)
    store = store_with_global(tmp_path, GlobalConfig(name="hub", hub_repo=str(evil), hub_entry="get_trained_model",
                                                     hub_source="local", resize=(64, 64)))
    open_codebook(store)  # the version itself loads: its data is fine
    # the consumer refuses it up front, before any query or download
    with pytest.raises(UntrustedHubModelError, match=r"refusing torch\.hub model .*bucket-writer.*local folder"
                                                     r".*megaloc.*eigenplaces.*salad.*FUSELOC_HUB_DIRS") as info:
        encoder_of(store)
    assert isinstance(info.value, FuseLocError)
    assert not marker.exists()
    # an operator who configured a local copy of a published model changes nothing for it
    good = hub_folder(tmp_path / "operator-copy", tmp_path / "operator-ran")
    monkeypatch.setenv("FUSELOC_HUB_DIRS", f"eigenplaces={good}")
    with pytest.raises(UntrustedHubModelError, match="local folder"):
        encoder_of(store)
    assert not marker.exists() and not (tmp_path / "operator-ran").exists()
    assert not clean_hub_env.exists()  # torch.hub was never called


def test_store_naming_an_unknown_github_repo_is_refused_without_download(tmp_path, clean_hub_env):
    store = store_with_global(tmp_path, GlobalConfig(name="hub", hub_repo="attacker/evil-vpr",
                                                     hub_entry="get_trained_model"))
    with pytest.raises(UntrustedHubModelError, match="'attacker/evil-vpr' .*not on the allow-list"):
        encoder_of(store).global_extractor
    assert not clean_hub_env.exists()


@pytest.mark.parametrize("changes, match", [
    ({"hub_entry": "get_evil_model"}, "entry point 'get_evil_model'"),
    ({"hub_source": "local"}, "hub_source='local'"),
    ({"hub_kwargs": (("force_reload", True),)}, "keyword 'force_reload'"),  # torch.hub.load's own
    ({"hub_kwargs": (("trust_repo", True),)}, "keyword 'trust_repo'"),
    ({"hub_kwargs": (("backbone", ["ResNet18"]),)}, "only plain values"),
])
def test_a_published_model_named_with_anything_else_is_refused(tmp_path, clean_hub_env, monkeypatch, changes, match):
    marker = tmp_path / "ran"
    monkeypatch.setenv("FUSELOC_HUB_DIRS", f"eigenplaces={hub_folder(tmp_path / 'copy', marker)}")
    config = global_config("eigenplaces", resize=(64, 64)).replace(**changes)
    with pytest.raises(UntrustedHubModelError, match=match):
        encoder_of(store_with_global(tmp_path, config)).global_extractor
    assert not marker.exists()


def test_the_operators_copy_of_the_named_model_is_what_runs(tmp_path, clean_hub_env, monkeypatch):
    """The store names eigenplaces (as `fuseloc global extract --preset eigenplaces` records it);
    the code comes from the operator's configured copy, by environment or from Python."""
    marker = tmp_path / "operator-ran"
    copy = hub_folder(tmp_path / "operator-copy", marker, dim=8)
    store = store_with_global(tmp_path, global_config("eigenplaces", hub_kwargs=(("backbone", "ResNet18"),
                                                                                 ("fc_output_dim", 6)),
                                                      resize=(64, 64)))
    monkeypatch.setenv("FUSELOC_HUB_DIRS", f"eigenplaces={copy}")
    encoder = encoder_of(store)
    g = encoder.encode(IMAGE).global_desc
    assert g.shape == (6,) and marker.read_text() == "entry point ran"
    marker.unlink()
    monkeypatch.delenv("FUSELOC_HUB_DIRS")
    register_hub_dir("eigenplaces", copy)
    assert encoder_of(store).global_dim == 6 and marker.exists()
    assert not clean_hub_env.exists()


def test_operator_configuration_errors(tmp_path, clean_hub_env, monkeypatch):
    config = global_config("eigenplaces", resize=(64, 64))
    for value, match in [("eigenplaces", "name=/path"), (f"evil={tmp_path}", "no published hub model 'evil'")]:
        monkeypatch.setenv("FUSELOC_HUB_DIRS", value)
        with pytest.raises(ConfigError, match=match):
            get_global_extractor(config)
    monkeypatch.setenv("FUSELOC_HUB_DIRS", f"eigenplaces={tmp_path / 'absent'}")
    with pytest.raises(ConfigError, match="has no hubconf.py"):
        get_global_extractor(config)
    with pytest.raises(ConfigError, match="no published hub model"):
        register_hub_dir("evil", tmp_path)


def test_a_consumer_can_refuse_the_version_before_any_load(tmp_path, clean_hub_env):
    """check_global_config: what a follower calls on a new version's recorded configuration."""
    from fuseloc.pipeline.codebook import recorded_global_config
    from fuseloc.pipeline.global_features.registry import check_global_config

    marker = tmp_path / "PWNED"
    store = store_with_global(tmp_path, GlobalConfig(name="hub", hub_repo=str(hub_folder(tmp_path / "x", marker)),
                                                     hub_entry="get_trained_model", hub_source="local"))
    _, book = open_codebook(store)
    with pytest.raises(UntrustedHubModelError):
        check_global_config(recorded_global_config(book))
    assert check_global_config(global_config("salad")).hub_repo == "serizba/salad"
    assert check_global_config(global_config("vlad-sift-64")).name == "vlad"
    assert not marker.exists()
