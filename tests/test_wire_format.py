"""The service's wire format and input guards without Ray (the service itself answers them in
tests/test_serving.py): safetensors features bodies read and written by the reference
`safetensors` library and by ours, every malformed body refused with a RequestError (never
another exception), bounded JSON, cameras checked for plausibility, the PnP iteration cap, and the 500 path of the ASGI
guard (an app that fails on purpose: the real service has no request that fails)."""
from __future__ import annotations

import json
import logging
import struct
import types

import httpx
import numpy as np
import pytest
import safetensors.numpy as stn

from fuseloc.pipeline.localize import LocalizerConfig
from fuseloc.serving.codec import (
    RequestError,
    decode_features,
    decode_flf1,
    decode_safetensors,
    encode_features,
    encode_safetensors,
)
from fuseloc.serving.validation import (
    Unprocessable,
    camera_from_dict,
    check_name,
    json_depth,
    loads_bounded,
    parse_camera,
)

CAMERA = {"model": "PINHOLE", "width": 640, "height": 480, "params": [500.0, 500.0, 320.0, 240.0]}


def features(n=50, d=128, g=256, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.uniform(0, 600, (n, 2)).astype(np.float32), rng.normal(size=(n, d)).astype(np.float32),
            rng.normal(size=g).astype(np.float32))


def st_body(kp, desc, glob, metadata=None, **tensors):
    arrays = {"keypoints": kp, "descriptors": desc, "global": glob, **tensors}
    return stn.save(arrays, metadata={"camera": json.dumps(CAMERA), "name": "q.jpg"} if metadata is None else metadata)


def rewrite_header(body: bytes, edit) -> bytes:
    (n,) = struct.unpack("<Q", body[:8])
    header = json.loads(body[8:8 + n])
    edit(header)
    head = json.dumps(header).encode()
    return struct.pack("<Q", len(head)) + head + body[8 + n:]


def test_safetensors_bodies_from_the_reference_library_and_ours_agree():
    kp, desc, glob = features()
    camera = camera_from_dict(CAMERA)
    for desc_dtype in (np.float32, np.float16, np.float64):
        req = decode_safetensors(st_body(kp, desc.astype(desc_dtype), glob.astype(desc_dtype)), 100)
        assert req.name == "q.jpg" and req.camera.params.tolist() == CAMERA["params"]
        np.testing.assert_array_equal(req.local.keypoints, kp)
        np.testing.assert_array_equal(req.local.descriptors, desc.astype(desc_dtype).astype(np.float32))
    ours = encode_safetensors((kp, desc), glob, camera, "q.jpg")
    loaded = stn.load(ours)  # the reference reader opens what the client sends
    np.testing.assert_array_equal(loaded["keypoints"], kp)
    np.testing.assert_array_equal(loaded["descriptors"], desc)
    assert decode_features(ours, 100).name == "q.jpg"  # told apart from FLF1 by its first bytes
    assert decode_features(encode_features((kp, desc), glob, camera, "q.jpg"), 100).name == "q.jpg"
    half = encode_safetensors((kp, desc), glob, camera, descriptor_dtype="float16")
    assert len(half) < 0.6 * len(ours)
    # the camera may come from outside the body instead, never from both
    outside = st_body(kp, desc, glob, metadata={"name": "q.jpg"})
    assert decode_safetensors(outside, 100, camera="PINHOLE 640 480 500 500 320 240").camera.width == 640
    with pytest.raises(RequestError, match="twice"):
        decode_safetensors(ours, 100, camera="PINHOLE 640 480 500 500 320 240")
    with pytest.raises(RequestError, match="missing camera"):
        decode_safetensors(outside, 100)


@pytest.mark.parametrize("what, mutate, words", [
    ("too short", lambda b: b[:5], "8-byte header length"),
    ("header beyond the body", lambda b: struct.pack("<Q", 1 << 40) + b[8:], "exceeds the body"),
    ("not JSON", lambda b: b[:8] + b"#" + b[9:], "not valid JSON"),
    ("deep header", lambda b: struct.pack("<Q", 20002) + b"[" * 10001 + b"]" * 10001, "nested"),
    ("missing tensor", lambda b: rewrite_header(b, lambda h: h.pop("global")), "exactly the tensors"),
    ("extra tensor", None, "exactly the tensors"),
    ("integer dtype", lambda b: rewrite_header(b, lambda h: h["descriptors"].update(dtype="I32")), "dtype"),
    ("overflowing shape", lambda b: rewrite_header(b, lambda h: h["descriptors"].update(shape=[4, 2 ** 62])),
     "not valid JSON"),
    ("huge shape", lambda b: rewrite_header(b, lambda h: h["descriptors"].update(shape=[50, 2 ** 40])), "shape"),
    ("wrong byte count", lambda b: rewrite_header(b, lambda h: h["global"].update(shape=[255])), "does not fill"),
    ("offsets beyond the data", lambda b: rewrite_header(b, lambda h: h["global"].update(data_offsets=[0, 1 << 30])),
     "data_offsets"),
    ("overlapping tensors", lambda b: rewrite_header(b, lambda h: h["keypoints"].update(
        data_offsets=h["descriptors"]["data_offsets"][:1] + [h["descriptors"]["data_offsets"][0] + 400])),
     "contiguous"),
    ("trailing bytes", lambda b: b + b"\0" * 8, "after the last tensor"),
    ("metadata not strings", lambda b: rewrite_header(b, lambda h: h["__metadata__"].update(camera=CAMERA)),
     "strings to strings"),
    ("camera metadata not JSON", lambda b: rewrite_header(b, lambda h: h["__metadata__"].update(camera="{x")),
     "not valid JSON"),
    ("lone surrogate name", lambda b: rewrite_header(b, lambda h: h["__metadata__"].update(name="\ud800")),
     "not a valid query name"),
    ("too many keypoints", lambda b: st_body(*features(n=101)), "limit of 100"),
])
def test_malformed_safetensors_bodies_are_refused_with_a_message(what, mutate, words):
    body = st_body(*features())
    if what == "extra tensor":
        bad = st_body(*features(), extra=np.zeros(3, np.float32))
    else:
        bad = mutate(body)
    with pytest.raises(RequestError, match=words):
        decode_safetensors(bad, 100)


def test_flf1_bodies_are_bounded_too():
    kp, desc, glob = features()
    body = encode_features((kp, desc), glob, camera_from_dict(CAMERA), "q.jpg")
    (n,) = struct.unpack("<I", body[4:8])
    header = json.loads(body[8:8 + n])

    def with_header(h):
        head = json.dumps(h).encode() if isinstance(h, dict) else h
        return b"FLF1" + struct.pack("<I", len(head)) + head + body[8 + n:]

    deep = b"[" * 30000 + b"]" * 30000
    for bad, words in [
        (b"FLF1" + struct.pack("<I", len(deep)) + deep, "exceeds|nested"),
        (with_header({**header, "arrays": {**header["arrays"], "descriptors": {"dtype": "<f4", "shape": [4, 2 ** 62]}}}),
         "not valid JSON"),
        (with_header({**header, "arrays": {**header["arrays"], "descriptors": {"dtype": "<f4", "shape": [50, 2 ** 44]}}}),
         "shape"),
        (with_header({**header, "name": "\ud800"}), "valid query name"),
        (with_header({**header, "camera": {**CAMERA, "width": 2 ** 31}}), "width"),
        (with_header({**header, "camera": {**CAMERA, "width": 1e30}}), "width"),
        (with_header(json.dumps(header).replace("500.0", "1" + "0" * 400, 1).encode()), "digits"),
    ]:
        with pytest.raises(RequestError, match=words):
            decode_flf1(bad, 100)


def test_json_is_parsed_with_bounded_depth_size_numbers_and_keys():
    assert json_depth(b'{"a": [[1], "[[[["]}') == 3
    assert loads_bounded(b'{"a": [1, 2.5]}', "x") == {"a": [1, 2.5]}
    for bad, words in [(b"[" * 30000, "nested"), (b"[" * 9 + b"]" * 9, "nested"), (b"1" + b"0" * 400, "digits"),
                       (b"[1e400]", "out of range"), (b"[NaN]", "not allowed"), (b'{"a": 1, "a": 2}', "duplicate"),
                       (b'"\xed\xa0\x80"', "not valid JSON"), (b" " * (70 << 10), "exceeds")]:
        with pytest.raises(RequestError, match=words):
            loads_bounded(bad, "x")


@pytest.mark.parametrize("camera, words", [
    ({**CAMERA, "width": 2 ** 31}, "width"), ({**CAMERA, "width": 1e30}, "width"), ({**CAMERA, "height": 0}, "height"),
    ({**CAMERA, "width": True}, "width"), ({**CAMERA, "params": [-500.0, 500.0, 320.0, 240.0]}, "focal length"),
    ({**CAMERA, "params": [0.0, 500.0, 320.0, 240.0]}, "focal length"),
    ({**CAMERA, "params": [500.0, 1e300, 320.0, 240.0]}, "focal length"),
    ({**CAMERA, "params": [500.0, 500.0, -1.0, 240.0]}, "principal point"),
    ({**CAMERA, "params": [500.0, 500.0, 320.0, 481.0]}, "principal point"),
    ({"model": "OPENCV", "width": 640, "height": 480, "params": [500, 500, 320, 240, 1e9, 0, 0, 0]}, "distortion"),
    ({**CAMERA, "params": [500.0, 500.0, 320.0]}, "takes 4 params"), ({**CAMERA, "model": "FOV"}, "unknown model"),
    ({**CAMERA, "extra": 1}, "unknown field"), ([1, 2], "expected an object"),
])
def test_implausible_cameras_are_refused(camera, words):
    with pytest.raises(Unprocessable, match=words):
        camera_from_dict(camera)


def test_camera_text_forms():
    assert parse_camera("SIMPLE_RADIAL 640 480 500 320 240 0.01").params.tolist() == [500, 320, 240, 0.01]
    assert parse_camera(json.dumps(CAMERA)).width == 640
    for bad in (f"PINHOLE {2 ** 31} 480 500 500 320 240", "PINHOLE 640 480 500 500 320 1e400",
                "PINHOLE 640 480 0x10 500 320 240", json.dumps({**CAMERA, "params": [10 ** 400, 1, 1, 1]})):
        with pytest.raises(Unprocessable):
            parse_camera(bad)
    with pytest.raises(Unprocessable, match="characters exceed"):
        parse_camera("PINHOLE " + "1 " * 2000)
    assert check_name("rear/1417176458999821.jpg") == "rear/1417176458999821.jpg"
    for bad in ("", "\ud800", "a\nb", 'a"b', "x" * 257, None):
        with pytest.raises(Unprocessable):
            check_name(bad)


def test_the_pnp_iteration_cap_follows_the_budget():
    """RANSAC iterations x matches x 20 ns fit the budget; a query with at most 1,000 matches keeps
    the localizer's own cap (10,000) at the default 2 s; the served localizer itself is never changed. (The
    16,384-keypoint request against a real map: tests/test_serving.py.)"""
    from fuseloc.serving.app import budgeted_localizer, pnp_iteration_cap
    from fuseloc.serving.config import ServeConfig

    budget = ServeConfig().pnp_budget_s
    assert pnp_iteration_cap(16384, budget) == 6103 and pnp_iteration_cap(2048, 0.5) == 12207
    assert pnp_iteration_cap(10 ** 9, 0.001) == 1
    localizer = types.SimpleNamespace(config=LocalizerConfig())
    capped, cap = budgeted_localizer(localizer, 16384, budget)
    assert cap == 6103 and capped.config.pose.max_iterations == cap and capped.config.pose.min_iterations == 1000
    assert localizer.config.pose.max_iterations == 10_000  # the localizer's own cap (LOCALIZER_POSE)
    assert budgeted_localizer(localizer, 1000, budget) == (localizer, None)
    tiny = budgeted_localizer(localizer, 16384, 0.01)[0].config.pose
    assert tiny.max_iterations == 30 and tiny.min_iterations == 30


def test_an_exception_that_escapes_is_a_500_with_a_request_id_and_no_traceback(caplog):
    """The guard around the service's routes, on an app whose route fails on purpose."""
    import asyncio

    from fastapi import FastAPI

    from fuseloc.serving import runtime
    from fuseloc.serving.app import InternalErrorGuard

    app = FastAPI()
    app.add_middleware(InternalErrorGuard)

    @app.get("/boom")
    async def boom():
        raise ZeroDivisionError("secret internal state")

    async def call():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.get("/boom", headers={"x-request-id": "req-123"})

    before = runtime.COUNTERS["internal_errors"]
    with caplog.at_level(logging.ERROR, logger="fuseloc.serving.app"):
        response = asyncio.run(call())
    assert response.status_code == 500
    body = response.json()
    assert body == {"error": "InternalError", "detail": body["detail"], "request_id": "req-123"}
    assert "req-123" in body["detail"] and "secret" not in response.text and "Traceback" not in response.text
    assert runtime.COUNTERS["internal_errors"] == before + 1
    record = next(r for r in caplog.records if "req-123" in r.getMessage())
    assert record.exc_info[0] is ZeroDivisionError  # the traceback is in the log
