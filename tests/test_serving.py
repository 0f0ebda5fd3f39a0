"""The localization service, for real: a fountain-P11 map built here (pycolmap SIFT at 640 px,
3D points triangulated from the ground-truth poses, VLAD-16 global descriptors over the same
SIFT features; published VPR weights cannot be had here), published into a real codebook store,
served by Ray Serve on 127.0.0.1 and queried over HTTP. Poses must equal the in-process
Localizer's (same inputs, PoseLib seed fixed) and be near the ground truth; bad input gets a
4xx with a message while the replica stays healthy; a newly published version is swapped in
while requests keep flowing."""
from __future__ import annotations

import json
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from fuseloc.core.errors import ConfigError, FormatError
from fuseloc.core.features import FeatureConfig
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
    RequestError,
    decode_features,
    encode_features,
)
from fuseloc.serving.config import (
    ServeConfig,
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
LIMITS = dict(max_body_bytes=8 << 20, max_keypoints=4096, max_image_side=4096, max_image_pixels=8_000_000)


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
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    config = ServeConfig(map=str(fountain["store"]), port=port, poll_interval_s=0.5, replica_cpus=0.5,
                         batch_wait_timeout_s=0.05, health_check_period_s=2.0, **LIMITS)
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
    for bad, match in [(body[:-3], "truncated"), (body + b"x", "unexpected bytes"), (b"PK\x03\x04" + body[4:], "FLF1"),
                       (body[:8] + b"#" + body[9:], "JSON")]:
        with pytest.raises(RequestError, match=match):
            decode_features(bad, max_keypoints=4096)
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
    for variant in ("light", "heavy"):
        for q in fountain["queries"]:
            local, g = fountain["local"][q.name], fountain["global"][q.name]
            remote = client.localize_features(local, g, q.camera, q.name, variant=variant)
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
        ("oversized image", dict(content=png(5000, 8), params={"camera": "PINHOLE 5000 8 1 1 2500 4"},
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
        assert http.get("/healthz").json()["status"] == "ok", what


def test_openapi_maps_and_health(service):
    http = service["http"]
    schema = http.get("/openapi.json").json()
    body = schema["paths"]["/localize"]["post"]["requestBody"]["content"]
    assert {FEATURES_CONTENT_TYPE, "image/jpeg", "multipart/form-data"} <= set(body)
    maps = http.get("/maps").json()["maps"]
    assert maps[0]["versions"] == ["v000001"] and maps[0]["serving"]["variants"] == ["heavy", "light"]
    assert http.get("/healthz").json()["version"] == "v000001"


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
