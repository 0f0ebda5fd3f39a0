"""The service and the batch job give the same poses on the rendered tiny city (seed 0).

The scene is rendered here (no shared data needed), the map triangulated from SIFT at full size
(the demo's features, 256 keypoints to stay quick), VLAD-16 over the same SIFT descriptors (the
real offline global descriptor; no published place-recognition weights can be had here), and the
fused codebook published into a codebook store. Then the batch job (`localize_batch`, Ray Data,
features extracted from the images by its stage-1 actors) localizes every query, and the real Ray
Serve application on 127.0.0.1 serving the same store gets every query image over HTTP (extracted
on the server with the networks the codebook records). Both use the same pose settings (the
pipeline's 8 px RANSAC, seed 0) and the flat index, so poses must agree to 1e-6. One real local
Ray session (`ray_session`); Serve is shut down at the end, Ray stays up.
"""
from __future__ import annotations

import dataclasses
import socket
from dataclasses import replace

import numpy as np
import pytest

from fuseloc.jobs.batch_localize import BATCH_PRESETS, localize_batch
from fuseloc.jobs.demo import DEMO_FEATURES
from fuseloc.jobs.localize_set import (
    build_codebook_stage,
    extract_global,
    extract_local,
    map_model,
    pipeline_preset,
)
from fuseloc.pipeline.scene import make_scene
from fuseloc.serving.config import serve_preset
from fuseloc.storage.codebook_store import import_codebook
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.queries import read_query_list
from fuseloc.storage.records import read_records

# The paper's formula: on the tiny scene at 256 SIFT keypoints and VLAD-16 it returns more poses than the
# default fusion; this test compares two consumers of one map (their returned and refused queries alike).
CONFIG = pipeline_preset("fuseloc-heavy-paper").with_feature(**{**DEMO_FEATURES, "max_keypoints": 256})
CONFIG = replace(CONFIG, global_descriptor=replace(CONFIG.global_descriptor, num_clusters=16))
# Two 0.5-CPU actors fit the test session's 2 CPUs beside the Serve replica (0.5 CPU).
BATCH = replace(BATCH_PRESETS["heavy"], batch_size=4, extract_cpus=0.5, match_cpus=0.5)
# Measured on seed 0 (256 SIFT keypoints, VLAD-16, heavy, the paper's formula): 5 of 8 poses come back
# unverified but only 2 are right (the others 24-308 m off); verification (on by default) returns
# exactly those 2, by both paths (docs/verification.md). The floor keeps at least one returned pose to compare.
MIN_LOCALIZED = 1 / 8


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The rendered tiny city, its map and fused codebook (a .npz and a store holding it)."""
    out = tmp_path_factory.mktemp("service_vs_batch")
    # rendered in this process: the same bytes as on worker processes (tests/test_scene.py), without
    # starting them
    manifest = make_scene(out / "scene", preset="tiny", seed=0, workers=1)
    m = load_manifest(manifest).check().resolve()
    features = out / "features"
    model = map_model(m, CONFIG, out)
    extract_local(m, CONFIG.feature, features, "db")
    db_global = extract_global(m, CONFIG.global_descriptor, out, "db", features)
    codebook = build_codebook_stage(model, CONFIG.feature, features, db_global, CONFIG.fusion, out)
    store = out / "store"
    assert import_codebook(codebook, store) == "v000001"
    return {"out": out, "manifest": m, "store": store, "queries": read_query_list(m.queries)}


@pytest.fixture(scope="module")
def batch(ray_session, tiny):
    """The batch job's records, by query name (images extracted by its stage-1 actors)."""
    localize_batch(tiny["manifest"], tiny["store"], BATCH, tiny["out"] / "batch")
    return {r.name: r for r in read_records(tiny["out"] / "batch" / "records-heavy.parquet")}


@pytest.fixture(scope="module")
def service(ray_session, tiny, batch):
    """The real Serve application on a free loopback port; shut down at the end (Ray stays up).
    Depends on `batch` so the batch job's actors are gone before the replica takes its CPU."""
    from ray import serve

    from fuseloc.serving.app import deploy
    from fuseloc.serving.client import LocalizationClient

    port = free_port()
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    # the service's own default localizer for the heavy variant: the batch preset's, not coupled here
    config = serve_preset("default", map=str(tiny["store"]), port=port, replica_cpus=0.5,
                          health_check_period_s=2.0, follow_latest=False)
    config = config.replace(localizer=config.localizer.for_variant("heavy"))
    try:
        with LocalizationClient(deploy(config), timeout=120) as client:
            yield {"client": client, "config": config}
    finally:
        serve.shutdown()


def test_both_paths_use_the_same_localizer_settings(service):
    """The service's default heavy localizer and the batch preset are one LocalizerConfig (the
    service sets FAISS to one thread per replica; nothing else differs)."""
    served = service["config"].localizer_config("heavy")
    assert dataclasses.replace(served, index=dataclasses.replace(served.index, num_threads=None)) == BATCH.localizer
    assert served.pose.seed == 0 and served.variant == "heavy"


def test_images_over_http_give_the_batch_poses(tiny, batch, service):
    client, queries = service["client"], tiny["queries"]
    assert sorted(batch) == sorted(q.name for q in queries) and len(queries) == 8
    remote = {q.name: client.localize_image(tiny["manifest"].images / q.name, q.camera, name=q.name)
              for q in queries}
    assert {n for n, r in remote.items() if r.localized} == {n for n, r in batch.items() if r.localized}
    for name, r in remote.items():
        b = batch[name]
        assert r.variant == b.variant == "heavy" and r.info["map"]["version"] == "v000001", name
        assert (r.num_matches, r.num_inliers) == (b.num_matches, b.num_inliers), name
        assert r.info["retrieved"] == b.info["retrieved"], name
        if b.localized:
            np.testing.assert_allclose(r.cam_from_world.rotation.matrix(), b.cam_from_world.rotation.matrix(),
                                       atol=1e-6, rtol=0, err_msg=name)
            np.testing.assert_allclose(r.cam_from_world.translation, b.cam_from_world.translation,
                                       atol=1e-6, rtol=0, err_msg=name)
    localized = sum(r.localized for r in remote.values()) / len(remote)
    print(f"localized fraction (service = batch): {localized:.3f}")
    assert localized >= MIN_LOCALIZED
