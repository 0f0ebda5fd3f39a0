"""What goes over the wire: the compact binary encoding of precomputed query features, cameras,
and the JSON form of a localization result. Shared by the service and its client.

Features body (`Content-Type: application/x-fuseloc-features`), all little-endian:

    b"FLF1" | uint32 header length H | H bytes of UTF-8 JSON header | raw arrays, back to back

    header = {"name": "q.jpg",
              "camera": {"model": "PINHOLE", "width": 640, "height": 480, "params": [fx, fy, cx, cy]},
              "arrays": {"keypoints":   {"dtype": "<f4", "shape": [N, 2]},
                         "descriptors": {"dtype": "<f2" | "<f4", "shape": [N, D]},
                         "global":      {"dtype": "<f2" | "<f4", "shape": [G]}}}

Arrays follow in that order, C-contiguous; the body must end exactly after the last one. No
pickle anywhere: the header is JSON, the arrays are read with `np.frombuffer`. Keypoints are
COLMAP pixels (top-left pixel centre at (0.5, 0.5)).
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np
import pycolmap

from ..core.errors import FuseLocError
from ..core.features import LocalFeatures
from ..core.geometry import camera_center, quat_wxyz, rotation_from_wxyz
from ..core.results import LocalizationResult
from ..storage.queries import camera_model_param_counts

FEATURES_CONTENT_TYPE = "application/x-fuseloc-features"
IMAGE_CONTENT_TYPES = ("image/jpeg", "image/png")
MAGIC = b"FLF1"
MAX_HEADER_BYTES = 64 << 10
ARRAY_ORDER = ("keypoints", "descriptors", "global")
_DTYPES = {"keypoints": ("<f4",), "descriptors": ("<f2", "<f4"), "global": ("<f2", "<f4")}


class RequestError(FuseLocError, ValueError):
    """A request the service refuses; `status` is its HTTP status code."""

    status = 400


class PayloadTooLarge(RequestError):
    status = 413


class Conflict(RequestError):
    status = 409


class UnsupportedMediaType(RequestError):
    status = 415


class Unprocessable(RequestError):
    status = 422


# ----------------------------------------------------------------------------- cameras


def camera_to_dict(camera: pycolmap.Camera) -> dict:
    return {"model": camera.model.name, "width": int(camera.width), "height": int(camera.height),
            "params": [float(p) for p in camera.params]}


def camera_from_dict(d) -> pycolmap.Camera:
    """{"model", "width", "height", "params"} (COLMAP model and parameter order) -> Camera.
    Raises Unprocessable naming the bad field."""
    if not isinstance(d, dict):
        raise Unprocessable(f"camera: expected an object with model, width, height, params; got {type(d).__name__}")
    missing = [k for k in ("model", "width", "height", "params") if k not in d]
    if missing:
        raise Unprocessable(f"camera: missing {', '.join(missing)}")
    counts = camera_model_param_counts()
    model = d["model"]
    if model not in counts:
        raise Unprocessable(f"camera: unknown model {model!r}; known: {', '.join(sorted(counts))}")
    w, h, params = d["width"], d["height"], d["params"]
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0) or isinstance(w, bool):
        raise Unprocessable(f"camera: width and height must be positive integers, got {w!r}, {h!r}")
    if not isinstance(params, list) or len(params) != counts[model]:
        raise Unprocessable(f"camera: model {model} takes {counts[model]} params, got "
                            f"{len(params) if isinstance(params, list) else params!r}")
    if not all(isinstance(p, (int, float)) and not isinstance(p, bool) and math.isfinite(p) for p in params):
        raise Unprocessable("camera: params must be finite numbers")
    return pycolmap.Camera(model=model, width=w, height=h, params=[float(p) for p in params])


def parse_camera(text: str) -> pycolmap.Camera:
    """A camera from a JSON object or an hloc query-list tail `MODEL WIDTH HEIGHT params...`."""
    text = (text or "").strip()
    if not text:
        raise RequestError("missing camera intrinsics (a `camera` field: JSON or 'MODEL WIDTH HEIGHT params...')")
    if text.startswith("{"):
        try:
            return camera_from_dict(json.loads(text))
        except json.JSONDecodeError as e:
            raise Unprocessable(f"camera: not valid JSON ({e})") from None
    fields = text.split()
    if len(fields) < 3:
        raise Unprocessable(f"camera: expected 'MODEL WIDTH HEIGHT params...', got {text!r}")
    try:
        w, h, params = int(fields[1]), int(fields[2]), [float(p) for p in fields[3:]]
    except ValueError:
        raise Unprocessable(f"camera: WIDTH, HEIGHT and params must be numbers, got {text!r}") from None
    return camera_from_dict({"model": fields[0], "width": w, "height": h, "params": params})


# ----------------------------------------------------------------------------- features


def encode_features(local: LocalFeatures | tuple[np.ndarray, np.ndarray], global_desc: np.ndarray,
                    camera: pycolmap.Camera, name: str = "query", descriptor_dtype: str = "float32") -> bytes:
    """Query features -> a features body. local: LocalFeatures or (keypoints `[N x 2]`,
    descriptors `[N x D]`); global_desc `[G]`. descriptor_dtype "float16" halves the payload
    (descriptors and global; the service then localizes the rounded values)."""
    keypoints, descriptors = (local.keypoints, local.descriptors) if isinstance(local, LocalFeatures) else local
    dtype = {"float32": "<f4", "float16": "<f2"}.get(descriptor_dtype)
    if dtype is None:
        raise Unprocessable(f"descriptor_dtype must be float32 or float16, got {descriptor_dtype!r}")
    arrays = {"keypoints": np.ascontiguousarray(keypoints, "<f4"),
              "descriptors": np.ascontiguousarray(descriptors, dtype),
              "global": np.ascontiguousarray(np.asarray(global_desc).reshape(-1), dtype)}
    header = {"name": str(name), "camera": camera_to_dict(camera),
              "arrays": {k: {"dtype": a.dtype.str, "shape": list(a.shape)} for k, a in arrays.items()}}
    head = json.dumps(header).encode()
    return b"".join([MAGIC, struct.pack("<I", len(head)), head, *(arrays[k].tobytes() for k in ARRAY_ORDER)])


@dataclass
class FeatureRequest:
    """A decoded features body: local features (scores = 1), global `[G]` float32, camera."""

    name: str
    camera: pycolmap.Camera
    local: LocalFeatures
    global_desc: np.ndarray


def _shape(name: str, spec, ndim: int) -> tuple[int, ...]:
    shape = spec.get("shape") if isinstance(spec, dict) else None
    if (not isinstance(shape, list) or len(shape) != ndim
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise Unprocessable(f"features: {name} needs a shape of {ndim} non-negative integers, got {shape!r}")
    return tuple(shape)


def decode_features(body: bytes, max_keypoints: int) -> FeatureRequest:
    """Parse and validate a features body. Sizes are checked against the header before any
    array is read; the arrays are views of `body` converted to float32 (no pickle)."""
    if not body:
        raise RequestError("empty request body")
    if len(body) < 8 or body[:4] != MAGIC:
        raise RequestError(f"features: body does not start with {MAGIC!r} (encode it with "
                           "fuseloc.serving.codec.encode_features)")
    (head_len,) = struct.unpack("<I", body[4:8])
    if head_len > MAX_HEADER_BYTES or 8 + head_len > len(body):
        raise RequestError(f"features: header length {head_len} exceeds the body ({len(body)} bytes) or "
                           f"{MAX_HEADER_BYTES} bytes")
    try:
        header = json.loads(body[8:8 + head_len])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RequestError(f"features: header is not valid JSON ({e})") from None
    if not isinstance(header, dict) or not isinstance(header.get("arrays"), dict):
        raise RequestError("features: header must be an object with 'arrays'")
    if "camera" not in header:
        raise RequestError("features: missing camera intrinsics ('camera' in the header)")
    camera = camera_from_dict(header["camera"])
    specs = header["arrays"]
    missing = [k for k in ARRAY_ORDER if k not in specs]
    if missing:
        raise RequestError(f"features: missing array(s) {', '.join(missing)}")
    shapes = {"keypoints": _shape("keypoints", specs["keypoints"], 2),
              "descriptors": _shape("descriptors", specs["descriptors"], 2),
              "global": _shape("global", specs["global"], 1)}
    n = shapes["keypoints"][0]
    if shapes["keypoints"][1] != 2 or shapes["descriptors"][0] != n:
        raise Unprocessable(f"features: keypoints {list(shapes['keypoints'])} and descriptors "
                            f"{list(shapes['descriptors'])} must be [N x 2] and [N x D]")
    if n > max_keypoints:
        raise PayloadTooLarge(f"features: {n} keypoints exceed this service's limit of {max_keypoints}")
    offset, arrays = 8 + head_len, {}
    for key in ARRAY_ORDER:
        dtype = specs[key].get("dtype")
        if dtype not in _DTYPES[key]:
            raise Unprocessable(f"features: {key} dtype must be one of {', '.join(_DTYPES[key])}, got {dtype!r}")
        count = int(np.prod(shapes[key]))
        nbytes = count * np.dtype(dtype).itemsize
        if offset + nbytes > len(body):
            raise RequestError(f"features: body ends inside {key} (truncated: {len(body)} bytes)")
        arrays[key] = np.frombuffer(body, dtype, count, offset).reshape(shapes[key]).astype(np.float32)
        offset += nbytes
    if offset != len(body):
        raise RequestError(f"features: {len(body) - offset} unexpected bytes after the arrays")
    name = str(header.get("name") or "query")
    local = LocalFeatures(arrays["keypoints"], arrays["descriptors"], np.ones(n, np.float32),
                          (camera.width, camera.height))
    return FeatureRequest(name, camera, local, arrays["global"])


# ----------------------------------------------------------------------------- results


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def pose_to_dict(cam_from_world: pycolmap.Rigid3d) -> dict:
    return {"cam_from_world": {"qvec_wxyz": [float(v) for v in quat_wxyz(cam_from_world.rotation)],
                               "tvec": [float(v) for v in cam_from_world.translation]},
            "camera_center": [float(v) for v in camera_center(cam_from_world)]}


def result_to_dict(result: LocalizationResult, map_name: str, version: str) -> dict:
    """The service's JSON response for one query."""
    return {
        "name": result.name,
        "localized": result.localized,
        "reason": result.reason,
        "variant": result.variant,
        "pose": pose_to_dict(result.cam_from_world) if result.localized else None,
        "num_matches": int(result.num_matches),
        "num_inliers": int(result.num_inliers),
        "timings": {k: float(v) for k, v in result.timings.items()},
        "map": {"name": map_name, "version": version},
        "info": _jsonable(result.info),
    }


def result_from_dict(d: dict) -> LocalizationResult:
    """A response back into the pipeline's LocalizationResult; `info["map"]` holds the map
    name and version that answered."""
    pose = None
    if d.get("pose"):
        p = d["pose"]["cam_from_world"]
        pose = pycolmap.Rigid3d(rotation_from_wxyz(p["qvec_wxyz"]), np.array(p["tvec"], np.float64))
    info = {**d.get("info", {}), "map": d.get("map", {})}
    return LocalizationResult(name=d["name"], cam_from_world=pose, num_matches=d.get("num_matches", 0),
                              num_inliers=d.get("num_inliers", 0), timings=d.get("timings", {}),
                              variant=d.get("variant", ""), reason=d.get("reason", ""), info=info)
