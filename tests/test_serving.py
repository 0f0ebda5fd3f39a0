"""The localization service, for real: a fountain-P11 map built here (pycolmap SIFT at 640 px,
3D points triangulated from the ground-truth poses, VLAD-16 global descriptors over the same
SIFT features; published VPR weights cannot be had here), published into a real codebook store,
served by Ray Serve on 127.0.0.1 and queried over HTTP. Poses must equal the in-process
Localizer's (same inputs, PoseLib seed fixed) and be near the ground truth; bad input gets a
4xx with a message while the replica stays healthy; a newly published version is swapped in
while requests keep flowing, and one that fails to load is refused while the last good one
serves. The hardening of issue 14 (each input that once answered 500, time budgets, a slow body,
a full queue, the schema against schemathesis with every check) and the published wire format
of issue 15 (a features request built from the spec alone) are tested here, against the real
service on 127.0.0.1."""
from __future__ import annotations

import json
import logging
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from fuseloc.core.errors import ConfigError, FormatError
from fuseloc.core.features import FeatureConfig, LocalFeatures
from fuseloc.core.geometry import pose_error
from fuseloc.jobs.localize_set import (
    PipelineConfig,
    build_codebook_stage,
    extract_global,
    extract_local,
    map_model,
    vlad_for,
)
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.localize import Localizer, LocalizerConfig
from fuseloc.serving.codec import (
    FEATURES_CONTENT_TYPE,
    SAFETENSORS_CONTENT_TYPE,
    RequestError,
    decode_features,
    decode_flf1,
    encode_features,
    encode_safetensors,
)
from fuseloc.serving.config import (
    ServeConfig,
    http_options,
    read_serve_config,
    to_serve_config,
    write_serve_config,
)
from fuseloc.storage.codebook_file import load_codebook, read_global_descriptors
from fuseloc.storage.codebook_store import CodebookStore, import_codebook
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.images import read_image
from fuseloc.storage.poses import read_poses
from fuseloc.storage.queries import read_query_list
from fuseloc.storage.strecha import import_strecha

FEATURE = FeatureConfig("sift", max_keypoints=1024, resize_max=640)
PIPELINE = PipelineConfig(feature=FEATURE, global_descriptor=vlad_for(FEATURE, 16), fusion=FusionConfig(lambda_=0.5))
IMAGE_QUERY = "fountain-P11/images/0004.jpg"
LIMITS = dict(max_body_bytes=8 << 20, max_keypoints=4096, max_image_side=4096, max_image_pixels=8_000_000,
              body_timeout_s=3.0, pnp_budget_s=0.5, max_ongoing_requests=8, max_queued_requests=4)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def fountain(tmp_path_factory, strecha_root):
    """The map (two codebooks: lambda 0.5 published as v000001, lambda 1 kept for the swap)
    and the query features, built with the project's own job stages."""
    out = tmp_path_factory.mktemp("serving")
    manifest = import_strecha(strecha_root / "fountain-P11", out / "data")
    model = map_model(manifest, PIPELINE, out)
    features = out / "features"
    extract_local(manifest, FEATURE, features, "db")
    db_global = extract_global(manifest, PIPELINE.global_descriptor, out, "db", features)
    codebook_a = build_codebook_stage(model, FEATURE, features, db_global, PIPELINE.fusion, out)
    codebook_b = build_codebook_stage(model, FEATURE, features, db_global, FusionConfig(lambda_=1.0), out)
    store = out / "store"
    assert import_codebook(codebook_a, store) == "v000001"
    store_path = extract_local(manifest, FEATURE, features, "queries")
    queries = read_query_list(out / "data" / "queries.txt")
    qglobal = read_global_descriptors(extract_global(manifest, PIPELINE.global_descriptor, out, "queries",
                                                     features)).as_dict()
    local = FeatureStore(store_path)
    return {"out": out, "store": store, "codebooks": (codebook_a, codebook_b), "queries": queries,
            "local": {q.name: local.get(q.name) for q in queries}, "global": qglobal,
            "truth": read_poses(out / "data" / "ground_truth.txt")}


@pytest.fixture(scope="module")
def service(ray_session, fountain):
    """The real Serve application on a free loopback port, deployed from its Serve config."""
    from ray import serve

    from fuseloc.serving.app import deploy

    port = free_port()
    config = ServeConfig(map=str(fountain["store"]), port=port, poll_interval_s=0.5, replica_cpus=0.5,
                         batch_wait_timeout_s=0.05, health_check_period_s=2.0, **LIMITS)
    serve.start(http_options=http_options(config))
    url = deploy(config)
    with httpx.Client(base_url=url, timeout=60) as http:
        yield {"url": url, "http": http, "config": config}
    serve.shutdown()


@pytest.fixture(scope="module")
def client(service):
    from fuseloc.serving.client import LocalizationClient

    with LocalizationClient(service["url"]) as c:
        yield c


def localizers(codebook_path) -> dict[str, Localizer]:
    codebook = load_codebook(codebook_path)
    return {v: Localizer(codebook, config=LocalizerConfig(variant=v)) for v in ("light", "heavy")}


def assert_same_pose(a, b):
    assert a.localized and b.localized, (a.reason, b.reason)
    assert a.num_inliers == b.num_inliers and a.num_matches == b.num_matches
    np.testing.assert_allclose(a.cam_from_world.matrix(), b.cam_from_world.matrix(), atol=1e-6, rtol=0)


# ----------------------------------------------------------------------------- no Ray needed


def test_codec_round_trip_is_exact_and_refuses_bad_bodies(fountain):
    q = fountain["queries"][0]
    local, g = fountain["local"][q.name], fountain["global"][q.name]
    body = encode_features(local, g, q.camera, q.name)
    req = decode_features(body, max_keypoints=4096)
    assert req.name == q.name and req.camera.params.tolist() == q.camera.params.tolist()
    assert np.array_equal(req.local.keypoints, local.keypoints) and np.array_equal(req.local.descriptors, local.descriptors)
    assert np.array_equal(req.global_desc, g)
    assert len(encode_features(local, g, q.camera, descriptor_dtype="float16")) < 0.6 * len(body)
    for bad, match in [(body[:-3], "truncated"), (body + b"x", "unexpected bytes"), (body[:8] + b"#" + body[9:], "JSON")]:
        with pytest.raises(RequestError, match=match):
            decode_features(bad, max_keypoints=4096)
    with pytest.raises(RequestError, match="FLF1"):
        decode_flf1(b"PK\x03\x04" + body[4:], max_keypoints=4096)
    with pytest.raises(RequestError, match="limit of 100"):
        decode_features(body, max_keypoints=100)


def test_serve_config_file_round_trip_and_validation(tmp_path):
    from ray.serve.schema import ServeDeploySchema

    config = ServeConfig(map="/maps/city", num_replicas=2, port=8123, version="v000003", max_batch_size=4)
    ServeDeploySchema.model_validate(to_serve_config(config))  # what `serve deploy` accepts
    assert read_serve_config(write_serve_config(config, tmp_path / "serve.yaml")) == config
    auto = to_serve_config(config.replace(autoscaling=True, max_replicas=3))["applications"][0]["deployments"][0]
    assert auto["autoscaling_config"]["max_replicas"] == 3 and "num_replicas" not in auto
    assert auto["max_ongoing_requests"] >= config.max_batch_size
    with pytest.raises(ConfigError, match="max_ongoing_requests"):
        ServeConfig(max_batch_size=16, max_ongoing_requests=8)
    (tmp_path / "bad.yaml").write_text("applications: [\n")
    with pytest.raises(FormatError, match="bad.yaml"):
        read_serve_config(tmp_path / "bad.yaml")


def test_serve_cli_writes_the_cluster_config(fountain, tmp_path):
    from fuseloc.jobs.cli import main

    path = tmp_path / "serve.yaml"
    assert main(["serve", str(fountain["store"]), "--replicas", "3", "--port", "8999", "--write-config", str(path)]) == 0
    config = read_serve_config(path)
    assert (config.num_replicas, config.port, config.host) == (3, 8999, "127.0.0.1")
    assert Path(config.map) == fountain["store"].resolve()
    assert main(["serve", str(tmp_path / "missing"), "--write-config", str(path)]) == 2


# ----------------------------------------------------------------------------- over HTTP


def test_features_over_http_equal_in_process_and_ground_truth(fountain, client):
    reference = localizers(fountain["codebooks"][0])
    for variant, wire in [("light", "safetensors"), ("heavy", "safetensors"), ("light", "flf1"), ("heavy", "flf1")]:
        for q in fountain["queries"]:
            local, g = fountain["local"][q.name], fountain["global"][q.name]
            remote = client.localize_features(local, g, q.camera, q.name, variant=variant, wire=wire)
            assert remote.info["map"] == {"name": "store", "version": "v000001"}
            assert remote.variant == variant and remote.timings["total"] > 0
            assert_same_pose(remote, reference[variant].localize_features(local, g, q.camera, q.name))
            dt, dr = pose_error(remote.cam_from_world, fountain["truth"][q.name])
            assert dt < 0.25 and dr < 2.0, (q.name, variant, dt, dr)


def test_concurrent_requests_are_batched_without_changing_results(fountain, client):
    reference = localizers(fountain["codebooks"][0])["light"]
    queries = fountain["queries"][:3] * 3
    with ThreadPoolExecutor(len(queries)) as pool:
        results = list(pool.map(lambda q: client.localize_features(fountain["local"][q.name], fountain["global"][q.name],
                                                                   q.camera, q.name), queries))
    assert max(r.info.get("batch_size", 1) for r in results) > 1  # the matching ran in shared batches
    for q, r in zip(queries, results):
        assert_same_pose(r, reference.localize_features(fountain["local"][q.name], fountain["global"][q.name],
                                                        q.camera, q.name))


def test_image_over_http_equals_in_process_extraction(fountain, client, service, strecha_root):
    q = next(q for q in fountain["queries"] if q.name == IMAGE_QUERY)
    codebook = load_codebook(fountain["codebooks"][0])
    path = strecha_root / q.name
    # the codebook's own QueryEncoder, as every consumer builds it
    expected = Localizer(codebook, LocalizerConfig("light")).localize(read_image(path), q.camera, q.name)
    remote = client.localize_image(path, q.camera, name=q.name)  # multipart: image part + camera field
    assert_same_pose(remote, expected)
    assert remote.name == q.name and remote.timings["extract"] > 0
    cam = " ".join([q.camera.model.name, str(q.camera.width), str(q.camera.height), *(repr(float(p)) for p in q.camera.params)])
    raw = service["http"].post("/localize", params={"camera": cam}, content=path.read_bytes(),
                               headers={"content-type": "image/jpeg"})
    assert raw.status_code == 200, raw.text
    np.testing.assert_allclose(raw.json()["pose"]["camera_center"],
                               -expected.cam_from_world.rotation.matrix().T @ expected.cam_from_world.translation, atol=1e-6)


def test_bad_inputs_get_4xx_with_a_message_and_the_replica_stays_healthy(fountain, service, strecha_root):
    from PIL import Image

    http = service["http"]
    q = fountain["queries"][0]
    local, g = fountain["local"][q.name], fountain["global"][q.name]
    jpeg = (strecha_root / IMAGE_QUERY).read_bytes()
    cam = "PINHOLE 3072 2048 2759.48 2764.16 1520.69 1006.81"

    def feats(keypoints=local.keypoints, descriptors=local.descriptors, global_desc=g):
        return encode_features((keypoints, descriptors), global_desc, q.camera)

    def png(w, h):
        import io

        buf = io.BytesIO()
        Image.new("RGB", (w, h)).save(buf, "PNG")
        return buf.getvalue()

    n = 5000
    many = (np.random.default_rng(0).uniform(1, 600, (n, 2)).astype(np.float32), np.ones((n, 128), np.float32))
    features = {"content-type": FEATURES_CONTENT_TYPE}
    cases = [  # (what, request kwargs, status, words in the message)
        ("empty body", dict(content=b"", headers=features), 400, "empty"),
        ("not our encoding", dict(content=b"\x00" * 64, headers=features), 400, "FLF1"),
        ("truncated JPEG", dict(content=jpeg[: len(jpeg) // 2], params={"camera": cam},
                                headers={"content-type": "image/jpeg"}), 400, "truncated"),
        ("wrong content type", dict(content=b"hello", headers={"content-type": "text/plain"}), 415, "content type"),
        ("missing intrinsics", dict(content=jpeg, headers={"content-type": "image/jpeg"}), 400, "camera"),
        ("camera size mismatch", dict(content=jpeg, params={"camera": "PINHOLE 640 480 500 500 320 240"},
                                      headers={"content-type": "image/jpeg"}), 422, "3072 x 2048"),
        ("unknown camera model", dict(content=jpeg, params={"camera": "FISHY 3072 2048 1 2"},
                                      headers={"content-type": "image/jpeg"}), 422, "unknown model"),
        ("descriptor dimension", dict(content=feats(descriptors=local.descriptors[:, :64]), headers=features), 422,
         "dimension 64"),
        ("global dimension", dict(content=feats(global_desc=g[:100]), headers=features), 422, "global descriptor"),
        ("NaN descriptors", dict(content=feats(descriptors=np.full_like(local.descriptors, np.nan)), headers=features),
         422, "NaN"),
        ("too many keypoints", dict(content=feats(*many), headers=features), 413, "keypoints"),
        ("oversized image", dict(content=png(5000, 8), params={"camera": "PINHOLE 5000 8 5000 5000 2500 4"},
                                 headers={"content-type": "image/png"}), 413, "exceeds the limits"),
        ("oversized body", dict(content=b"\xff" * (9 << 20), headers={"content-type": "image/jpeg"}), 413, "limit"),
        ("unknown map version", dict(content=feats(), headers=features, params={"version": "v999999"}), 404, "v999999"),
        ("unknown variant", dict(content=feats(), headers=features, params={"variant": "medium"}), 422, "medium"),
        ("multipart without image", dict(data={"camera": cam}, files={"other": ("x", b"1")}), 400, "exactly one"),
    ]
    for what, kwargs, status, words in cases:
        response = http.post("/localize", **kwargs)
        assert response.status_code == status, (what, response.status_code, response.text)
        assert words.lower() in response.json()["detail"].lower(), (what, response.text)
        assert response.json()["request_id"] == response.headers["x-request-id"], what
        assert http.get("/healthz").json()["status"] == "ok", what


def _flf1(fountain, edit_header=None, raw_header: bytes | None = None) -> bytes:
    """An FLF1 body of the first query, its JSON header edited (or replaced by raw bytes)."""
    q = fountain["queries"][0]
    body = encode_features(fountain["local"][q.name], fountain["global"][q.name], q.camera, q.name)
    (n,) = struct.unpack("<I", body[4:8])
    if raw_header is None:
        header = json.loads(body[8:8 + n])
        edit_header(header)
        raw_header = json.dumps(header).encode()
    return b"FLF1" + struct.pack("<I", len(raw_header)) + raw_header + body[8 + n:]


def _set_camera(key, value):
    return lambda h: h["camera"].__setitem__(key, value)


def _set_descriptor_shape(h):
    h["arrays"]["descriptors"]["shape"] = [4, 2 ** 62]


def _big_integer_header(fountain) -> bytes:
    q = fountain["queries"][0]
    body = encode_features(fountain["local"][q.name], fountain["global"][q.name], q.camera, q.name)
    (n,) = struct.unpack("<I", body[4:8])
    header = json.loads(body[8:8 + n])
    text = json.dumps(header).replace(json.dumps(header["camera"]["params"][0]), "1" + "0" * 400, 1)
    return text.encode()


CAM_JSON = {"model": "PINHOLE", "width": 3072, "height": 2048, "params": [2759.48, 2764.16, 1520.69, 1006.81]}
#: The eight inputs that answered 500 before (issue 14, five causes): what, request, status.
FORMER_500 = {
    "json-nested-30000-deep": (lambda f, jpeg: dict(content=_flf1(f, raw_header=b"[" * 30000 + b"]" * 30000),
                                                    headers={"content-type": FEATURES_CONTENT_TYPE})),
    "width-1e30-in-body": (lambda f, jpeg: dict(content=_flf1(f, _set_camera("width", 1e30)),
                                                headers={"content-type": FEATURES_CONTENT_TYPE})),
    "width-2^31-in-body": (lambda f, jpeg: dict(content=_flf1(f, _set_camera("width", 2 ** 31)),
                                                headers={"content-type": FEATURES_CONTENT_TYPE})),
    "width-1e30-in-query": (lambda f, jpeg: dict(content=jpeg, headers={"content-type": "image/jpeg"},
                                                 params={"camera": json.dumps({**CAM_JSON, "width": 1e30})})),
    "width-2^31-in-query": (lambda f, jpeg: dict(content=jpeg, headers={"content-type": "image/jpeg"},
                                                 params={"camera": f"PINHOLE {2 ** 31} 2048 2759.48 2764.16 1520.69 "
                                                                   "1006.81"})),
    "integer-10^400": (lambda f, jpeg: dict(content=_flf1(f, raw_header=_big_integer_header(f)),
                                            headers={"content-type": FEATURES_CONTENT_TYPE})),
    "descriptor-shape-4x2^62": (lambda f, jpeg: dict(content=_flf1(f, _set_descriptor_shape),
                                                     headers={"content-type": FEATURES_CONTENT_TYPE})),
    "lone-surrogate-name": (lambda f, jpeg: dict(content=_flf1(f, lambda h: h.__setitem__("name", "\ud800")),
                                                 headers={"content-type": FEATURES_CONTENT_TYPE})),
}


@pytest.mark.parametrize("case", sorted(FORMER_500))
def test_inputs_that_answered_500_now_get_4xx(case, fountain, service, strecha_root):
    http = service["http"]
    response = http.post("/localize", **FORMER_500[case](fountain, (strecha_root / IMAGE_QUERY).read_bytes()))
    assert response.status_code in (400, 413, 422), (case, response.status_code, response.text)
    body = response.json()
    assert set(body) == {"error", "detail", "request_id"} and body["detail"], body
    assert "Traceback" not in response.text
    assert http.get("/healthz").json()["internal_errors"] == 0


@pytest.mark.parametrize("params, words", [
    ([-2759.48, 2764.16, 1520.69, 1006.81], "focal length"), ([0.0, 2764.16, 1520.69, 1006.81], "focal length"),
    ([2759.48, 1e300, 1520.69, 1006.81], "focal length"), ([2759.48, 2764.16, -3.0, 1006.81], "principal point"),
    ([2759.48, 2764.16, 1520.69, 4096.0], "principal point"),
])
def test_implausible_intrinsics_are_refused(params, words, fountain, service, strecha_root):
    http = service["http"]
    camera = {**CAM_JSON, "params": params}
    for request in (dict(content=_flf1(fountain, lambda h: h.__setitem__("camera", camera)),
                         headers={"content-type": FEATURES_CONTENT_TYPE}),
                    dict(content=(strecha_root / IMAGE_QUERY).read_bytes(), headers={"content-type": "image/jpeg"},
                         params={"camera": " ".join(["PINHOLE", "3072", "2048", *map(repr, params)])})):
        response = http.post("/localize", **request)
        assert response.status_code == 422 and words in response.json()["detail"], response.text


def test_duplicate_parts_and_parameters_are_refused(fountain, service, strecha_root):
    http = service["http"]
    q = fountain["queries"][0]
    jpeg = (strecha_root / IMAGE_QUERY).read_bytes()
    feats = encode_safetensors(fountain["local"][q.name], fountain["global"][q.name], q.camera, q.name)
    cam = "PINHOLE 3072 2048 2759.48 2764.16 1520.69 1006.81"
    cases = [
        ("two image parts", dict(files=[("image", ("a.jpg", jpeg, "image/jpeg")), ("image", ("b.jpg", jpeg, "image/jpeg"))],
                                 data={"camera": cam}), "image sent more than once"),
        ("two features parts", dict(files=[("features", ("a", feats)), ("features", ("b", feats))]),
         "features sent more than once"),
        ("two camera fields", dict(files=[("image", ("a.jpg", jpeg, "image/jpeg"))], data={"camera": [cam, cam]}),
         "camera sent more than once"),
        ("camera twice", dict(files=[("image", ("a.jpg", jpeg, "image/jpeg"))], data={"camera": cam},
                              params={"camera": cam}), "camera given twice"),
        ("variant twice", dict(content=feats, headers={"content-type": SAFETENSORS_CONTENT_TYPE},
                               params=[("variant", "light"), ("variant", "heavy")]), "variant given more than once"),
        ("camera in body and query", dict(content=feats, headers={"content-type": SAFETENSORS_CONTENT_TYPE},
                                          params={"camera": cam}), "camera given twice"),
    ]
    for what, kwargs, words in cases:
        response = http.post("/localize", **kwargs)
        assert response.status_code == 400 and words in response.json()["detail"], (what, response.text)


def _random_features(n: int, camera, seed=0):
    rng = np.random.default_rng(seed)
    keypoints = rng.uniform(1, [camera.width - 1, camera.height - 1], (n, 2)).astype(np.float32)
    descriptors = rng.normal(size=(n, 128)).astype(np.float32)
    return keypoints, descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)


def test_random_keypoints_are_capped_and_answered_within_the_pnp_budget(fountain, service):
    """16,384 random keypoints (the request that held a replica for 42 s) are refused at once:
    the map was built with 1,024 per image, so a request may carry 2,048. At that cap, random
    keypoints (2,048 matches at ~0 inliers, RANSAC's worst case) are answered within the PnP
    budget, its iteration cap (RANSAC's own or the budget's) held."""
    from fuseloc.serving.app import pnp_iteration_cap

    http, config = service["http"], service["config"]
    q = fountain["queries"][0]
    g = fountain["global"][q.name]
    assert http.get("/maps").json()["maps"][0]["client"]["max_keypoints"] == 2048
    body = encode_safetensors(_random_features(16384, q.camera), g, q.camera, "random-16k", descriptor_dtype="float16")
    t = time.perf_counter()
    response = http.post("/localize", content=body, headers={"content-type": SAFETENSORS_CONTENT_TYPE})
    elapsed = time.perf_counter() - t
    print(f"16,384 random keypoints: HTTP {response.status_code} in {elapsed:.3f} s")
    assert response.status_code == 413 and "limit of 2048" in response.json()["detail"], response.text
    assert elapsed < 2.0
    body = encode_safetensors(_random_features(2048, q.camera), g, q.camera, "random-2k")
    t = time.perf_counter()
    response = http.post("/localize", content=body, headers={"content-type": SAFETENSORS_CONTENT_TYPE})
    elapsed = time.perf_counter() - t
    result = response.json()
    print(f"2,048 random keypoints: HTTP {response.status_code} in {elapsed:.3f} s, PnP {result['timings']['pose']:.3f} s "
          f"({result['info'].get('pnp_max_iterations')} iterations at most, budget {config.pnp_budget_s} s)")
    assert response.status_code == 200 and not result["localized"] and result["num_matches"] == 2048
    # RANSAC's own cap or the budget's, whichever is lower (info reports the budget's)
    own = config.localizer.pose.max_iterations
    assert result["info"].get("pnp_max_iterations", own) == min(pnp_iteration_cap(2048, config.pnp_budget_s), own)
    assert result["timings"]["pose"] < config.pnp_budget_s + 0.1
    assert elapsed < config.pnp_budget_s + 5.0


def test_the_16k_random_keypoint_request_is_answered_within_the_pnp_budget(fountain):
    """The request that held a replica for 42 s, through the service's own PnP step at the
    default budget (2 s): 16,384 random keypoints fused and matched against the real map, then
    RANSAC capped at 6,103 iterations, answered within the budget however loaded the machine."""
    import asyncio

    from fuseloc.serving.app import estimate_within_budget

    budget = ServeConfig().pnp_budget_s
    q = fountain["queries"][0]
    localizer = localizers(fountain["codebooks"][0])["light"]
    keypoints, descriptors = _random_features(16384, q.camera)
    local = LocalFeatures(keypoints, descriptors, np.ones(16384, np.float32), (q.camera.width, q.camera.height))
    query = localizer.fuse_query(local, fountain["global"][q.name], q.camera, "random-16k")
    (matches,) = localizer.search_fused([query])
    t = time.perf_counter()
    result = asyncio.run(estimate_within_budget(localizer, query, matches, budget))
    elapsed = time.perf_counter() - t
    print(f"16,384 random keypoints: {len(matches.rows)} matches, PnP answered in {elapsed:.2f} s "
          f"(budget {budget} s, at most {result.info['pnp_max_iterations']} iterations): {result.reason}")
    assert not result.localized and result.num_matches == 16384
    assert result.info["pnp_max_iterations"] == 6103
    assert elapsed < budget + 0.25


def _slow_client(port: int, declared: int = 1_000_000) -> socket.socket:
    """A request that declares `declared` bytes of body and sends 100 of them."""
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/x-safetensors\r\n"
              b"Content-Length: %d\r\n\r\n" % declared + b"\0" * 100)
    s.settimeout(30)
    return s


def _slow_clients(port: int, count: int = 20) -> list[socket.socket]:
    """`count` slow clients, 50 ms apart (those already open are closed if one fails)."""
    clients = []
    try:
        for _ in range(count):
            clients.append(_slow_client(port))
            time.sleep(0.05)
    except BaseException:
        for s in clients:
            s.close()
        raise
    return clients


def _answer(s: socket.socket, t0: float) -> tuple[float, bytes]:
    """(seconds until the response head arrived, the head)."""
    data = b""
    try:
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    except OSError:
        pass
    return time.perf_counter() - t0, data.split(b"\r\n\r\n")[0]


def test_slow_bodies_are_cut_off_and_a_full_queue_answers_503(service):
    """Twenty clients that declare 1 MB and send 100 bytes: those a replica admits (8) are cut
    off with 408 at body_timeout_s, the queue holds 4 more, and the others get 503 with
    Retry-After at once instead of waiting; the service answers normally afterwards."""
    config = service["config"]
    port = config.port
    t0 = time.perf_counter()
    clients = _slow_clients(port)
    with ThreadPoolExecutor(len(clients)) as pool:
        answers = list(pool.map(lambda s: _answer(s, t0), clients))
    for s in clients:
        s.close()
    timeouts = [t for t, head in answers if head.startswith(b"HTTP/1.1 408")]
    rejected = [(t, head) for t, head in answers if head.startswith(b"HTTP/1.1 503")]
    print(f"slow bodies: {len(timeouts)} cut off with 408 after {min(timeouts):.2f}-{max(timeouts):.2f} s, "
          f"{len(rejected)} refused with 503 after {max(t for t, _ in rejected):.2f} s at most")
    assert len(timeouts) + len(rejected) == len(clients), answers
    assert len(timeouts) >= config.max_ongoing_requests and rejected
    assert all(b"retry-after: 1" in head.lower() for _, head in rejected)
    assert min(timeouts) >= config.body_timeout_s
    # admitted at once: cut at the body timeout; queued ones: after one more timeout at most
    assert max(timeouts) < 2 * config.body_timeout_s + 3.0
    assert max(t for t, _ in rejected) < config.body_timeout_s  # refused, not kept waiting
    assert service["http"].get("/healthz").json()["status"] == "ok"


def test_the_client_waits_out_a_full_queue_after_retry_after(fountain, service, caplog):
    """Twenty slow bodies fill the replica and its queue. A client that may not retry gets the
    proxy's 503 as a ServiceError at once; the default-minded client waits Retry-After between
    tries and is answered, with the same pose, once the slow bodies are cut off. The slow clients
    then hang up mid-body, which is not the service's error."""
    from fuseloc.serving.client import LocalizationClient, ServiceError

    q = fountain["queries"][0]
    local, g = fountain["local"][q.name], fountain["global"][q.name]
    errors_before = service["http"].get("/healthz").json()["internal_errors"]
    clients = _slow_clients(service["config"].port)
    try:
        with LocalizationClient(service["url"], retries=0) as impatient, pytest.raises(ServiceError) as refused:
            impatient.localize_features(local, g, q.camera, q.name)
        assert refused.value.status == 503 and "backpressure" in refused.value.detail
        with caplog.at_level(logging.INFO, "fuseloc.serving.client"), \
                LocalizationClient(service["url"], retries=20) as patient:
            t = time.perf_counter()
            result = patient.localize_features(local, g, q.camera, q.name)
            elapsed = time.perf_counter() - t
    finally:
        for s in clients:
            s.close()
    retries = [r.getMessage() for r in caplog.records if "503" in r.getMessage()]
    print(f"answered after {len(retries)} retries in {elapsed:.2f} s: {retries[:1]}")
    assert retries and elapsed >= len(retries) * 1.0  # each retry waited the proxy's Retry-After: 1
    assert_same_pose(result, localizers(fountain["codebooks"][0])["light"].localize_features(local, g, q.camera, q.name))
    time.sleep(2.0)  # the replica sees the hang-ups at once; its handlers finish within this
    health = service["http"].get("/healthz").json()
    # the slow clients hung up mid-body: their fault, so no internal error was counted for them
    assert health["status"] == "ok" and health["internal_errors"] == errors_before, health


def test_retry_wait_reads_retry_after_and_caps_it():
    from fuseloc.serving.client import MAX_RETRY_WAIT_S, retry_wait_s

    def wait(value=None):
        return retry_wait_s(httpx.Response(503, headers={} if value is None else {"Retry-After": value}))

    assert wait("2") == 2.0 and wait("0.5") == 0.5 and wait() == 1.0
    assert wait("Wed, 21 Oct 2026 07:28:00 GMT") == 1.0 and wait("nan") == 1.0  # dates and junk: 1 s
    assert wait("86400") == MAX_RETRY_WAIT_S and wait("-3") == 0.0


def test_slow_headers_hold_no_replica(service):
    """Clients that never finish their headers hold only a socket in the HTTP proxy (uvicorn, as
    Ray Serve runs it, has no header timeout: docs/wire-format.md); requests keep being answered."""
    sockets = []
    try:
        for _ in range(30):
            s = socket.create_connection(("127.0.0.1", service["config"].port))
            s.sendall(b"POST /localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Ty")
            sockets.append(s)
        t = time.perf_counter()
        assert service["http"].get("/healthz").json()["status"] == "ok"
        assert time.perf_counter() - t < 2.0
    finally:
        for s in sockets:
            s.close()


def test_openapi_schema_is_valid_and_declares_what_the_service_answers(service):
    from openapi_spec_validator import validate

    http, config = service["http"], service["config"]
    schema = http.get("/openapi.json").json()
    validate(schema)  # a third-party OpenAPI 3.1 validator
    post = schema["paths"]["/localize"]["post"]
    assert set(post["responses"]) == {"200", "400", "404", "408", "409", "413", "415", "422", "500", "503"}
    refs = {c: r["content"]["application/json"]["schema"]["$ref"] for c, r in post["responses"].items()}
    assert refs.pop("200").endswith("/LocalizeResponse") and {r.rsplit("/", 1)[1] for r in refs.values()} == {"ErrorResponse"}
    assert "Retry-After" in post["responses"]["503"]["headers"]
    variant = next(p for p in post["parameters"] if p["name"] == "variant")["schema"]["anyOf"][0]
    assert variant["enum"] == ["light", "heavy"]
    body = post["requestBody"]["content"]
    assert {SAFETENSORS_CONTENT_TYPE, FEATURES_CONTENT_TYPE, "image/jpeg", "image/png", "multipart/form-data"} == set(body)
    form = body["multipart/form-data"]["schema"]["oneOf"]  # exactly one of image (with camera) or features
    assert [sorted(f["required"]) for f in form] == [["camera", "image"], ["features"]]
    assert all(f["additionalProperties"] is False for f in form)
    assert body[SAFETENSORS_CONTENT_TYPE]["schema"]["maxLength"] == config.max_body_bytes
    limits = schema["info"]["x-fuseloc-limits"]
    assert limits["pnp_budget_s"] == config.pnp_budget_s and limits["max_queued_requests"] == config.max_queued_requests
    maps = http.get("/maps").json()["maps"]
    assert maps[0]["versions"] == ["v000001"] and maps[0]["serving"]["variants"] == ["heavy", "light"]
    assert maps[0]["limits"]["body_timeout_s"] == config.body_timeout_s
    assert http.get("/healthz").json()["version"] == "v000001"
    # FastAPI's own errors have the same body: an unsupported method, a bad query parameter
    r = http.delete("/localize")
    assert r.status_code == 405 and "POST" in r.headers["allow"] and r.json()["error"] == "MethodNotAllowed"
    r = http.post("/localize", params={"name": "a\nb"}, content=b"x", headers={"content-type": "image/png"})
    assert r.status_code == 422 and set(r.json()) == {"error", "detail", "request_id"}


def test_schemathesis_with_all_checks(service, tmp_path):
    """schemathesis 4 with every check against the running service: every phase once over every
    operation (examples, coverage, fuzzing: a fixed number of generated cases per operation,
    seed 0, one worker; a count, not a time budget, so the run does the same work however loaded
    the machine is). tests/schemathesis.toml sets that count and says which refusals of a
    schema-valid binary body count as accepting it, and why."""
    config = Path(__file__).with_name("schemathesis.toml")
    st = Path(sys.executable).with_name("st")
    command = [str(st), "--config-file", str(config), "run", f"{service['url']}/openapi.json", "--checks", "all",
               "--workers", "1", "--request-timeout", "20", "--seed", "0"]
    t = time.perf_counter()
    run = subprocess.run(command, capture_output=True, text=True, timeout=150, cwd=tmp_path)
    summary = [line.strip() for line in run.stdout.splitlines()
               if any(word in line for word in ("generated", " passed", "Selected:", "Tested:"))]
    print(f"schemathesis ({time.perf_counter() - t:.0f} s): {' | '.join(summary)}")
    if run.returncode != 0:  # the failures, with long byte strings shortened
        report = run.stdout[run.stdout.find("FAILURES"):run.stdout.find("SUMMARY")] or run.stdout[-4000:]
        report = re.sub(r"((\\x[0-9a-f]{2})|[^\x20-\x7e\n]){40,}", "<bytes>", report)
        pytest.fail(f"schemathesis failed:\n{report[:8000]}\n{run.stderr[-2000:]}")
    assert "Fuzzing" in run.stdout and "Coverage" in run.stdout
    # every operation of the schema was selected and tested
    (selected, total), tested = re.search(r"Selected: (\d+)/(\d+)", run.stdout).groups(), \
        re.search(r"Tested: (\d+)", run.stdout).group(1)
    assert int(total) >= 3 and selected == total == tested, summary
    assert service["http"].get("/healthz").json()["internal_errors"] == 0


def test_a_features_request_built_from_the_published_spec_alone(fountain, service, strecha_root):
    """What a client in any language does, following docs/wire-format.md and /maps: the
    reference safetensors writer, a JSON camera, a plain HTTP POST (no FuseLoc client code)."""
    import safetensors.numpy

    http = service["http"]
    described = http.get("/maps").json()["maps"][0]["client"]
    assert described["local_features"]["name"] == "sift" and described["local_features"]["max_keypoints"] == 1024
    assert described["global_descriptor"]["name"] == "vlad"
    q = next(q for q in fountain["queries"] if q.name == IMAGE_QUERY)
    local, g = fountain["local"][q.name], fountain["global"][q.name]  # computed the way /maps says
    assert local.descriptors.shape[1] == described["local_features"]["descriptor_dim"]
    assert g.shape == (described["global_descriptor"]["dim"],) and len(local) <= described["max_keypoints"]
    camera = {"model": q.camera.model.name, "width": q.camera.width, "height": q.camera.height,
              "params": [float(p) for p in q.camera.params]}
    body = safetensors.numpy.save({"keypoints": np.asarray(local.keypoints, np.float32),
                                   "descriptors": np.asarray(local.descriptors, np.float16),
                                   "global": np.asarray(g, np.float32)},
                                  metadata={"camera": json.dumps(camera), "name": q.name})
    response = httpx.post(f"{service['url']}/localize", content=body, params={"variant": "heavy"},
                          headers={"content-type": "application/x-safetensors"}, timeout=60)
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["localized"] and answer["name"] == q.name and answer["variant"] == "heavy"
    p = answer["pose"]["cam_from_world"]
    import pycolmap

    from fuseloc.core.geometry import rotation_from_wxyz

    pose = pycolmap.Rigid3d(rotation_from_wxyz(p["qvec_wxyz"]), np.array(p["tvec"]))
    dt, dr = pose_error(pose, fountain["truth"][q.name])
    assert dt < 0.25 and dr < 2.0, (dt, dr)


def test_localize_images_cli_against_the_service(fountain, service, strecha_root, tmp_path):
    from fuseloc.jobs.cli import main
    from fuseloc.storage.queries import write_query_list

    q = next(q for q in fountain["queries"] if q.name == IMAGE_QUERY)
    queries = write_query_list([q], tmp_path / "queries.txt")
    out = tmp_path / "results.txt"
    assert main(["localize-images", service["url"], str(strecha_root), "--queries", str(queries),
                 "--out", str(out)]) == 0
    dt, dr = pose_error(read_poses(out)[q.name], fountain["truth"][q.name])
    assert dt < 0.25 and dr < 2.0
    for bad in (["--retries", "-1"], ["--concurrency", "0"]):  # refused before any request
        assert main(["localize-images", service["url"], str(strecha_root), "--queries", str(queries),
                     "--out", str(tmp_path / "refused.txt"), *bad]) == 2
    assert not (tmp_path / "refused.txt").exists()


class RequestLoop:
    """Sends one query over and over in a thread (bounded: 60 s or 400 requests) and records
    which map version answered each request, and any failure."""

    def __init__(self, client, body: bytes):
        self.client, self.body = client, body
        self.seen, self.errors, self._stop = [], [], threading.Event()
        self._thread = threading.Thread(target=self._run)

    def _run(self):
        deadline = time.monotonic() + 60
        while not self._stop.is_set() and time.monotonic() < deadline and len(self.seen) < 400:
            try:
                r = self.client.localize_encoded(self.body)
                self.seen.append((r.info["map"]["version"], r))
            except Exception as e:  # noqa: BLE001 (any failure fails the test)
                self.errors.append(e)

    def wait_for(self, version: str, count: int, timeout: float = 45) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self._thread.is_alive() and \
                sum(v == version for v, _ in self.seen) < count:
            time.sleep(0.05)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def check_moved(self, old: str, new: str) -> None:
        assert not self.errors, self.errors[:3]
        versions = [v for v, _ in self.seen]
        assert versions[0] == old and versions[-1] == new, versions
        assert set(versions[versions.index(new):]) == {new}, versions  # moved over once, never back


def test_hot_swap_to_a_published_version_drops_no_request(fountain, service, client):
    """A new version published while requests flow (follow_latest): afterwards v000002 serves."""
    q = fountain["queries"][1]
    local, g = fountain["local"][q.name], fountain["global"][q.name]
    body = encode_features(local, g, q.camera, q.name)
    with RequestLoop(client, body) as loop:
        loop.wait_for("v000001", 3)
        assert import_codebook(fountain["codebooks"][1], fountain["store"]) == "v000002"
        loop.wait_for("v000002", 3)
    loop.check_moved("v000001", "v000002")
    expected = localizers(fountain["codebooks"][1])["light"].localize_features(local, g, q.camera, q.name)
    assert_same_pose(loop.seen[-1][1], expected)
    old = service["http"].post("/localize", content=body, headers={"content-type": FEATURES_CONTENT_TYPE},
                               params={"version": "v000001"})
    assert old.status_code == 409 and "serves v000002" in old.json()["detail"]
    assert CodebookStore(fountain["store"]).latest() == "v000002"
    assert json.loads(service["http"].get("/healthz").text)["version"] == "v000002"


def publish_unloadable(codebook_path, store_path) -> tuple[str, Path]:
    """Publish a version whose db_global chunk is truncated after it was written (what a failing
    disk or a partial copy leaves): it passes publication and fails to load. Returns (version,
    the damaged file)."""
    codebook = load_codebook(codebook_path)
    store = CodebookStore(store_path)
    writer = store.begin(codebook.num_points, codebook.dim, meta=codebook.meta, db_names=codebook.db_image_names,
                         db_global=codebook.db_global,
                         transform_arrays={"truncation": codebook.truncation_state, "global_state": codebook.global_state})
    chunk = next(p for p in (Path(store_path) / writer.data_path / "db_global").rglob("*") if p.is_file()
                 and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:7])
    for start, stop in writer.chunk_ranges():
        writer.write_range(start, stop, point_ids=codebook.point_ids[start:stop], xyz=codebook.xyz[start:stop],
                           sums=codebook.sums[start:stop], counts=codebook.counts[start:stop])
    return writer.publish(), chunk


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def test_a_version_that_fails_to_load_is_refused_and_a_restarted_replica_serves_the_last_good_one(
        fountain, service, client, ray_session):
    """v000003 is published with a damaged chunk while requests flow: the follower refuses it,
    v000002 keeps answering every request, /healthz says degraded and names the refused version
    and its error. A replica killed and restarted by Serve comes back on v000002 too."""
    import ray

    http = service["http"]
    q = fountain["queries"][1]
    body = encode_safetensors(fountain["local"][q.name], fountain["global"][q.name], q.camera, q.name)
    with RequestLoop(client, body) as loop:
        loop.wait_for("v000002", 2)
        version, damaged = publish_unloadable(fountain["codebooks"][0], fountain["store"])
        assert version == "v000003"
        health = _wait(lambda: (h := http.get("/healthz").json())["refused"] and h, 30, "v000003 refused")
        seen = len(loop.seen)
        loop.wait_for("v000002", seen + 3)
    assert not loop.errors and {v for v, _ in loop.seen} == {"v000002"}
    assert health["status"] == "degraded" and health["version"] == "v000002"
    (refusal,) = health["refused"]
    assert refusal["version"] == "v000003" and "db_global" in refusal["error"], refusal
    print(f"refused: {refusal['error'][:300]}")

    before = http.get("/maps").json()["maps"][0]["serving"]["loaded_at"]
    (replica,) = [a for a in ray.util.list_named_actors(all_namespaces=True)
                  if a["name"].startswith("SERVE_REPLICA::fuseloc#Localizer#")]
    ray.kill(ray.get_actor(replica["name"], namespace=replica["namespace"]), no_restart=True)
    t = time.perf_counter()

    def restarted():
        try:
            maps = http.get("/maps", timeout=5)
        except httpx.HTTPError:
            return None
        return maps.status_code == 200 and maps.json()["maps"][0]["serving"]["loaded_at"] != before and maps.json()

    maps = _wait(restarted, 90, "a restarted replica serving")
    print(f"replica restarted and serving after {time.perf_counter() - t:.1f} s")
    assert maps["maps"][0]["serving"]["version"] == "v000002" and maps["maps"][0]["latest"] == "v000003"
    health = http.get("/healthz").json()
    assert health["status"] == "degraded" and [r["version"] for r in health["refused"]] == ["v000003"]
    assert client.localize_encoded(body).info["map"]["version"] == "v000002"
    assert damaged.is_file()


def test_reconfigure_pins_a_version_without_dropping_requests(fountain, service, client):
    """Redeploying with another user_config (here: pin v000001) reconfigures the running
    replicas in place; requests keep being answered throughout."""
    from fuseloc.serving.app import deploy

    q = fountain["queries"][1]
    body = encode_features(fountain["local"][q.name], fountain["global"][q.name], q.camera, q.name)
    with RequestLoop(client, body) as loop:
        loop.wait_for("v000002", 2)
        deploy(service["config"].replace(version="v000001", follow_latest=False))
        loop.wait_for("v000001", 3)
    loop.check_moved("v000002", "v000001")
    assert service["http"].get("/healthz").json()["version"] == "v000001"


def test_covisibility_vote_in_the_service_equals_in_process(fountain, service, client):
    """Reconfigured with the covisibility vote (the city preset's setting), replicas read the
    map model the codebook records and answer exactly what an in-process Localizer with the
    same vote does; an invalid setting is refused before it reaches a replica."""
    from fuseloc.pipeline.covisibility import CovisibilityFilterConfig
    from fuseloc.serving.app import deploy

    with pytest.raises(ConfigError, match="top_images"):
        service["config"].replace(localizer=service["config"].localizer.replace(covisibility=CovisibilityFilterConfig(0)))
    deploy(service["config"].replace(version="v000001", follow_latest=False,
                                     localizer=service["config"].localizer.replace(covisibility=CovisibilityFilterConfig(2))))
    codebook = load_codebook(fountain["codebooks"][0])
    voted = Localizer(codebook, config=LocalizerConfig(variant="heavy", covisibility=CovisibilityFilterConfig(2)))
    q = fountain["queries"][0]
    local, g = fountain["local"][q.name], fountain["global"][q.name]
    expected = voted.localize_features(local, g, q.camera, q.name)
    assert expected.info["covisibility_kept"] < expected.num_matches  # the vote dropped matches
    deadline = time.time() + 60
    while True:  # reconfigure is applied in place, replica by replica
        remote = client.localize_features(local, g, q.camera, q.name, variant="heavy")
        if remote.info.get("covisibility_kept") is not None or time.time() > deadline:
            break
        time.sleep(0.5)
    assert remote.info.get("covisibility_kept") == expected.info["covisibility_kept"]
    assert_same_pose(remote, expected)
