"""What the service checks in every request before any library sees it: bounded JSON, bounded
integers, overflow-safe shapes, safe names, plausible cameras. Every refusal is a RequestError
subclass whose `status` is the HTTP status code; nothing here raises anything else on any input.

    >>> loads_bounded(b'{"a": [1, 2]}', "header")
    {'a': [1, 2]}
    >>> check_name("fountain-P11/images/0004.jpg", "name")
    'fountain-P11/images/0004.jpg'

The limits are part of the published wire format (docs/wire-format.md) and of the OpenAPI
schema the service serves.
"""
from __future__ import annotations

import json
import math
import re
from functools import lru_cache

import numpy as np
import pycolmap

from ..core.errors import FuseLocError
from ..pipeline.pose import POSELIB_CAMERA_MODELS
from ..storage.queries import camera_model_param_counts

#: JSON documents a request may carry (camera objects, feature headers): nesting and size bounds,
#: checked on the raw bytes before the parser runs (a 30,000-deep array made it recurse).
MAX_JSON_DEPTH = 8
MAX_JSON_BYTES = 64 << 10
#: JSON integers longer than this are refused by the parser hook (10^400 overflowed math.isfinite).
MAX_INT_DIGITS = 15
#: Camera sizes: pycolmap stores them as 32-bit integers; no camera has a side beyond 2^16 px.
MAX_CAMERA_SIDE = 1 << 16
#: Focal lengths in multiples of the camera's longer side: ~170 deg to ~1 deg of field of view.
FOCAL_RANGE = (0.05, 50.0)
#: |distortion coefficient| bound (radial, tangential, fisheye, rational terms).
MAX_DISTORTION = 1e3
#: Array dimensions in a features body (each one; products are taken in Python integers).
MAX_ARRAY_DIM = 1 << 24
#: Query names: printable ASCII without quotes, backslashes or control characters, as in
#: hloc / COLMAP image names (`query/day/nexus4/IMG_0001.jpg`, `rear/1417176458999821.jpg`).
NAME_PATTERN = r"^[A-Za-z0-9_.,:;+=@~()\[\]/ -]{1,256}$"
#: Map versions: store ids (`v000002`) or a .npz file name.
VERSION_PATTERN = r"^[A-Za-z0-9_.+-]{1,128}$"
#: The camera query parameter / form field (hloc line or JSON object).
MAX_CAMERA_TEXT = 2048

_NAME = re.compile(NAME_PATTERN)
_VERSION = re.compile(VERSION_PATTERN)
_INT = re.compile(r"^[0-9]{1,6}$")
_FLOAT = re.compile(r"^[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]{1,3})?$")
_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)


class RequestError(FuseLocError, ValueError):
    """A request the service refuses; `status` is its HTTP status code."""

    status = 400


class PayloadTooLarge(RequestError):
    status = 413


class Conflict(RequestError):
    status = 409


class RequestTimeout(RequestError):
    status = 408


class ClientDisconnected(RequestError):
    """The client closed the connection before its body arrived: its fault, not the service's
    (never an internal error); the 400 goes nowhere but keeps the books straight."""

    status = 400


class UnsupportedMediaType(RequestError):
    status = 415


class Unprocessable(RequestError):
    status = 422


# ----------------------------------------------------------------------------- JSON


def json_depth(data: bytes) -> int:
    """Deepest nesting of arrays/objects in `data` (string contents ignored), in linear time
    without recursion. Unterminated strings count their brackets: it never under-counts."""
    stripped = _STRING.sub(b'""', data)
    arr = np.frombuffer(stripped, np.uint8)
    step = (np.isin(arr, (0x5B, 0x7B)).astype(np.int64) - np.isin(arr, (0x5D, 0x7D)).astype(np.int64))
    return int(np.cumsum(step).max()) if len(step) else 0


def _int_hook(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"integer with {len(text)} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _float_hook(text: str) -> float:
    if len(text) > 64:
        raise ValueError("number literal longer than 64 characters")
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text[:20]} is out of range")
    return value


def _constant_hook(text: str):
    raise ValueError(f"{text} is not allowed")


def _pairs_hook(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def loads_bounded(data: bytes | str, what: str, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH):
    """`json.loads` of untrusted bytes with its size, nesting, integer length and float range
    bounded and NaN/Infinity and duplicate keys refused. Raises RequestError (400) naming `what`."""
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    if len(raw) > max_bytes:
        raise PayloadTooLarge(f"{what}: JSON of {len(raw)} bytes exceeds {max_bytes} bytes")
    depth = json_depth(raw)
    if depth > max_depth:
        raise RequestError(f"{what}: JSON nested {depth} deep (at most {max_depth})")
    try:
        text = raw.decode("utf-8")
        return json.loads(text, parse_int=_int_hook, parse_float=_float_hook, parse_constant=_constant_hook,
                          object_pairs_hook=_pairs_hook)
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise RequestError(f"{what}: not valid JSON ({str(e)[:200]})") from None


# ----------------------------------------------------------------------------- names


def check_name(name, what: str = "name") -> str:
    """A query name echoed in responses: NAME_PATTERN (ASCII; lone surrogates could not be written)."""
    if not isinstance(name, str) or not _NAME.match(name):
        shown = ascii(name)[:80]
        raise Unprocessable(f"{what}: {shown} is not a valid query name (1-256 characters of letters, digits, "
                            f"space and _.,:;+=@~()[]/-)")
    return name


def check_version(version: str) -> str:
    if not _VERSION.match(version):
        raise Unprocessable(f"version: {ascii(version)[:80]} is not a valid version id")
    return version


# ----------------------------------------------------------------------------- cameras


@lru_cache(maxsize=None)
def _param_layout(model: str) -> tuple[tuple[int, ...], tuple[int, ...], int]:
    """(focal length indices, principal point indices, number of params) of a COLMAP model."""
    n = camera_model_param_counts()[model]
    probe = pycolmap.Camera(model=model, width=2, height=2, params=[1.0] * n)
    return tuple(probe.focal_length_idxs()), tuple(probe.principal_point_idxs()), n


def camera_models() -> list[str]:
    """The camera models a query may use: COLMAP's that PoseLib estimates poses with."""
    counts = camera_model_param_counts()
    return [m for m in POSELIB_CAMERA_MODELS if m in counts]


def _number(p) -> bool:
    return isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p)


def camera_from_dict(d) -> pycolmap.Camera:
    """{"model", "width", "height", "params"} (COLMAP model and parameter order) -> Camera, with
    every value range-checked before pycolmap sees it. Raises Unprocessable naming the field."""
    if not isinstance(d, dict):
        raise Unprocessable(f"camera: expected an object with model, width, height, params; got {type(d).__name__}")
    missing = [k for k in ("model", "width", "height", "params") if k not in d]
    if missing:
        raise Unprocessable(f"camera: missing {', '.join(missing)}")
    extra = sorted(set(d) - {"model", "width", "height", "params"})
    if extra:
        raise Unprocessable(f"camera: unknown field(s) {ascii(extra)[:100]}")
    model, w, h, params = d["model"], d["width"], d["height"], d["params"]
    known = camera_models()
    if not isinstance(model, str) or model not in known:
        raise Unprocessable(f"camera: unknown model {ascii(model)[:60]}; known: {', '.join(known)}")
    for key, v in (("width", w), ("height", h)):
        if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_CAMERA_SIDE):
            raise Unprocessable(f"camera: {key} must be an integer in 1..{MAX_CAMERA_SIDE}, got {ascii(v)[:40]}")
    focal_idx, pp_idx, count = _param_layout(model)
    if not isinstance(params, list) or len(params) != count:
        got = len(params) if isinstance(params, list) else ascii(params)[:40]
        raise Unprocessable(f"camera: model {model} takes {count} params, got {got}")
    if not all(_number(p) for p in params):
        raise Unprocessable("camera: params must be finite numbers")
    params = [float(p) for p in params]
    side = max(w, h)
    lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    for i in focal_idx:
        if not lo <= params[i] <= hi:
            raise Unprocessable(f"camera: focal length {params[i]:g} is not plausible for a {w} x {h} camera "
                                f"(expected {lo:g}..{hi:g} px, {FOCAL_RANGE[0]:g}..{FOCAL_RANGE[1]:g} x the longer side)")
    for i, size, axis in zip(pp_idx, (w, h), "xy"):
        if not 0 <= params[i] <= size:
            raise Unprocessable(f"camera: principal point c{axis} = {params[i]:g} lies outside the image (0..{size})")
    for i, p in enumerate(params):
        if i not in focal_idx and i not in pp_idx and abs(p) > MAX_DISTORTION:
            raise Unprocessable(f"camera: distortion parameter {i} = {p:g} exceeds {MAX_DISTORTION:g} in magnitude")
    return pycolmap.Camera(model=model, width=w, height=h, params=params)


def parse_camera(text) -> pycolmap.Camera:
    """A camera from a JSON object or an hloc query-list tail `MODEL WIDTH HEIGHT params...`."""
    if text is not None and not isinstance(text, str):
        raise Unprocessable("camera: expected text")
    text = (text or "").strip()
    if not text:
        raise RequestError("missing camera intrinsics (a `camera` field: JSON or 'MODEL WIDTH HEIGHT params...')")
    if len(text) > MAX_CAMERA_TEXT:
        raise Unprocessable(f"camera: {len(text)} characters exceed {MAX_CAMERA_TEXT}")
    if text.startswith("{"):
        try:
            return camera_from_dict(loads_bounded(text, "camera"))
        except RequestError as e:
            if isinstance(e, Unprocessable):
                raise
            raise Unprocessable(str(e)) from None
    fields = text.split()
    if len(fields) < 3 or len(fields) > 3 + 16:
        raise Unprocessable(f"camera: expected 'MODEL WIDTH HEIGHT params...', got {ascii(text)[:120]}")
    if not (_INT.match(fields[1]) and _INT.match(fields[2]) and all(_FLOAT.match(p) for p in fields[3:])):
        raise Unprocessable(f"camera: WIDTH and HEIGHT must be integers and params numbers, got {ascii(text)[:120]}")
    params = [float(p) for p in fields[3:]]
    return camera_from_dict({"model": fields[0], "width": int(fields[1]), "height": int(fields[2]),
                             "params": params})


def camera_to_dict(camera: pycolmap.Camera) -> dict:
    return {"model": camera.model.name, "width": int(camera.width), "height": int(camera.height),
            "params": [float(p) for p in camera.params]}


# ----------------------------------------------------------------------------- shapes


def checked_shape(what: str, shape, ndim: int) -> tuple[int, ...]:
    """A declared array shape: `ndim` non-negative integers, each at most MAX_ARRAY_DIM."""
    if (not isinstance(shape, list) or len(shape) != ndim
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_ARRAY_DIM for s in shape)):
        raise Unprocessable(f"features: {what} needs a shape of {ndim} integers in 0..{MAX_ARRAY_DIM}, "
                            f"got {ascii(shape)[:80]}")
    return tuple(shape)


def nbytes(shape: tuple[int, ...], itemsize: int) -> int:
    """Bytes of an array of `shape`, in Python integers (np.prod wraps around: [4, 2**62] -> 0)."""
    return math.prod(shape) * itemsize
