"""What goes over the wire: query features in a standard container, cameras, and the JSON form of
a localization result. Shared by the service and its client; the published specification is
docs/wire-format.md.

Features bodies (both little-endian, C order, no pickle anywhere):

- `application/x-safetensors` (the published format): a safetensors file
  (https://github.com/huggingface/safetensors) holding exactly three tensors, `keypoints`
  `[N x 2]` F32/F64 (COLMAP pixels of the original image: top-left pixel centre at (0.5, 0.5)),
  `descriptors` `[N x D]` F16/F32/F64 and `global` `[G]` F16/F32/F64, and in `__metadata__` the
  string `camera` (JSON `{"model", "width", "height", "params"}`, COLMAP model and parameter
  order) and optionally `name`. Any safetensors writer produces it:

      >>> safetensors.numpy.save({"keypoints": kp, "descriptors": d, "global": g},
      ...                        metadata={"camera": json.dumps(camera), "name": "q.jpg"})  # doctest: +SKIP

- `application/x-fuseloc-features` (FLF1, kept for existing clients):

      b"FLF1" | uint32 header length H | H bytes of UTF-8 JSON header | raw arrays, back to back
      header = {"name": "q.jpg", "camera": {...},
                "arrays": {"keypoints":   {"dtype": "<f4", "shape": [N, 2]},
                           "descriptors": {"dtype": "<f2" | "<f4", "shape": [N, D]},
                           "global":      {"dtype": "<f2" | "<f4", "shape": [G]}}}

Every size is checked against the body's length with Python integers before any array is read;
JSON is parsed with bounded size and depth (serving.validation).
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np
import pycolmap

from ..core.features import LocalFeatures
from ..core.geometry import camera_center, quat_wxyz, rotation_from_wxyz
from ..core.results import LocalizationResult
from .validation import (  # noqa: F401 (re-exported: the service's error types and camera codec)
    MAX_JSON_BYTES,
    ClientDisconnected,
    Conflict,
    PayloadTooLarge,
    RequestError,
    RequestTimeout,
    Unprocessable,
    UnsupportedMediaType,
    camera_from_dict,
    camera_to_dict,
    check_name,
    checked_shape,
    loads_bounded,
    nbytes,
    parse_camera,
)

SAFETENSORS_CONTENT_TYPE = "application/x-safetensors"
FEATURES_CONTENT_TYPE = "application/x-fuseloc-features"  # FLF1
FEATURE_CONTENT_TYPES = (SAFETENSORS_CONTENT_TYPE, FEATURES_CONTENT_TYPE)
IMAGE_CONTENT_TYPES = ("image/jpeg", "image/png")
MAGIC = b"FLF1"
MAX_HEADER_BYTES = MAX_JSON_BYTES
ARRAY_ORDER = ("keypoints", "descriptors", "global")
#: Largest descriptor dimensions a body may declare (a map's own are far below).
MAX_DESCRIPTOR_DIM = 4096
MAX_GLOBAL_DIM = 1 << 20
_FLF1_DTYPES = {"keypoints": ("<f4",), "descriptors": ("<f2", "<f4"), "global": ("<f2", "<f4")}
SAFETENSORS_DTYPES = {"F16": "<f2", "F32": "<f4", "F64": "<f8"}
_ST_ALLOWED = {"keypoints": ("F32", "F64"), "descriptors": ("F16", "F32", "F64"), "global": ("F16", "F32", "F64")}


# ----------------------------------------------------------------------------- features


@dataclass
class FeatureRequest:
    """A decoded features body: local features (scores = 1), global `[G]` float32, camera."""

    name: str
    camera: pycolmap.Camera
    local: LocalFeatures
    global_desc: np.ndarray


def _check_shapes(shapes: dict[str, tuple[int, ...]], max_keypoints: int) -> None:
    (n, two), (n2, d), (g,) = shapes["keypoints"], shapes["descriptors"], shapes["global"]
    if two != 2 or n2 != n:
        raise Unprocessable(f"features: keypoints {list(shapes['keypoints'])} and descriptors "
                            f"{list(shapes['descriptors'])} must be [N x 2] and [N x D]")
    if n > max_keypoints:
        raise PayloadTooLarge(f"features: {n} keypoints exceed this service's limit of {max_keypoints} "
                              "(GET /maps: max_keypoints)")
    if not 1 <= d <= MAX_DESCRIPTOR_DIM or not 1 <= g <= MAX_GLOBAL_DIM:
        raise Unprocessable(f"features: descriptor dimension {d} / global dimension {g} out of range "
                            f"(1..{MAX_DESCRIPTOR_DIM} / 1..{MAX_GLOBAL_DIM})")


def _request(name, camera_spec, camera_text: str | None, arrays: dict) -> FeatureRequest:
    if camera_spec is not None and camera_text is not None:
        raise RequestError("camera given twice: in the features body and as a `camera` parameter; send one")
    if camera_spec is None and camera_text is None:
        raise RequestError("features: missing camera intrinsics (in the body, or a `camera` parameter)")
    camera = parse_camera(camera_text) if camera_text is not None else camera_spec()
    name = check_name(name, "name") if name is not None else "query"
    n = len(arrays["keypoints"])
    local = LocalFeatures(arrays["keypoints"], arrays["descriptors"], np.ones(n, np.float32),
                          (camera.width, camera.height))
    return FeatureRequest(name, camera, local, arrays["global"])


def decode_features(body: bytes, max_keypoints: int, camera: str | None = None) -> FeatureRequest:
    """A features body in either format (told apart by its first bytes: FLF1 starts with the
    magic, safetensors with its 8-byte header length). `camera`: intrinsics given outside the
    body (query parameter or form field), refused when the body has them too."""
    if not body:
        raise RequestError("empty request body")
    if body[:4] == MAGIC:
        return decode_flf1(body, max_keypoints, camera)
    return decode_safetensors(body, max_keypoints, camera)


def decode_safetensors(body: bytes, max_keypoints: int, camera: str | None = None) -> FeatureRequest:
    """Parse and validate a safetensors features body (docs/wire-format.md)."""
    if len(body) < 8:
        raise RequestError(f"features: a safetensors body starts with an 8-byte header length; got {len(body)} bytes")
    (head_len,) = struct.unpack("<Q", body[:8])
    if head_len > MAX_HEADER_BYTES or 8 + head_len > len(body):
        raise RequestError(f"features: safetensors header length {head_len} exceeds the body ({len(body)} bytes) "
                           f"or {MAX_HEADER_BYTES} bytes (is this a safetensors file?)")
    header = loads_bounded(body[8:8 + head_len], "features: safetensors header", max_depth=4)
    if not isinstance(header, dict):
        raise RequestError("features: the safetensors header must be a JSON object")
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items()):
        raise RequestError("features: safetensors __metadata__ must map strings to strings")
    names = sorted(header)
    if names != sorted(ARRAY_ORDER):
        raise RequestError(f"features: the body must hold exactly the tensors {', '.join(ARRAY_ORDER)}; "
                           f"got {ascii(names)[:120]}")
    data_start, data_len = 8 + head_len, len(body) - 8 - head_len
    shapes, spans = {}, []
    for key, ndim in zip(ARRAY_ORDER, (2, 2, 1)):
        spec = header[key]
        if not isinstance(spec, dict):
            raise RequestError(f"features: tensor {key} must be described by an object")
        dtype = spec.get("dtype")
        if dtype not in _ST_ALLOWED[key]:
            raise Unprocessable(f"features: {key} dtype must be one of {', '.join(_ST_ALLOWED[key])}, "
                                f"got {ascii(dtype)[:20]}")
        shapes[key] = checked_shape(key, spec.get("shape"), ndim)
        offsets = spec.get("data_offsets")
        if (not isinstance(offsets, list) or len(offsets) != 2
                or not all(isinstance(o, int) and not isinstance(o, bool) and 0 <= o <= data_len for o in offsets)
                or offsets[0] > offsets[1]):
            raise RequestError(f"features: tensor {key} data_offsets must be [begin, end] within the "
                               f"{data_len}-byte data buffer, got {ascii(offsets)[:60]}")
        if offsets[1] - offsets[0] != nbytes(shapes[key], int(dtype[1:]) // 8):
            raise RequestError(f"features: tensor {key} of shape {list(shapes[key])} {dtype} does not fill its "
                               f"{offsets[1] - offsets[0]} bytes")
        spans.append((offsets[0], offsets[1], key, dtype))
    _check_shapes(shapes, max_keypoints)
    spans.sort()
    position = 0
    for begin, end, key, _ in spans:  # the safetensors rule: the buffer is tiled, no holes, no overlap
        if begin != position:
            raise RequestError(f"features: tensor {key} starts at byte {begin} of the data buffer, expected {position} "
                               "(safetensors data must be contiguous)")
        position = end
    if position != data_len:
        raise RequestError(f"features: {data_len - position} bytes after the last tensor")
    arrays = {key: np.frombuffer(body, SAFETENSORS_DTYPES[dtype], math.prod(shapes[key]), data_start + begin)
              .reshape(shapes[key]).astype(np.float32) for begin, _, key, dtype in spans}
    camera_spec = None
    if "camera" in meta:
        text = meta["camera"]
        camera_spec = lambda: camera_from_dict(loads_bounded(text, "features: camera metadata"))  # noqa: E731
    return _request(meta.get("name"), camera_spec, camera, arrays)


def decode_flf1(body: bytes, max_keypoints: int, camera: str | None = None) -> FeatureRequest:
    """Parse and validate an FLF1 body. Sizes are checked against the header before any array
    is read; the arrays are views of `body` converted to float32."""
    if len(body) < 8 or body[:4] != MAGIC:
        raise RequestError(f"features: body does not start with {MAGIC!r} (encode it with "
                           "fuseloc.serving.codec.encode_features)")
    (head_len,) = struct.unpack("<I", body[4:8])
    if head_len > MAX_HEADER_BYTES or 8 + head_len > len(body):
        raise RequestError(f"features: header length {head_len} exceeds the body ({len(body)} bytes) or "
                           f"{MAX_HEADER_BYTES} bytes")
    header = loads_bounded(body[8:8 + head_len], "features: header")
    if not isinstance(header, dict) or not isinstance(header.get("arrays"), dict):
        raise RequestError("features: header must be an object with 'arrays'")
    specs = header["arrays"]
    missing = [k for k in ARRAY_ORDER if k not in specs]
    if missing:
        raise RequestError(f"features: missing array(s) {', '.join(missing)}")
    if not all(isinstance(specs[k], dict) for k in ARRAY_ORDER):
        raise RequestError("features: each array must be described by an object")
    shapes = {k: checked_shape(k, specs[k].get("shape"), nd) for k, nd in zip(ARRAY_ORDER, (2, 2, 1))}
    _check_shapes(shapes, max_keypoints)
    offset, arrays = 8 + head_len, {}
    for key in ARRAY_ORDER:
        dtype = specs[key].get("dtype")
        if dtype not in _FLF1_DTYPES[key]:
            raise Unprocessable(f"features: {key} dtype must be one of {', '.join(_FLF1_DTYPES[key])}, "
                                f"got {ascii(dtype)[:20]}")
        size = nbytes(shapes[key], np.dtype(dtype).itemsize)
        if offset + size > len(body):
            raise RequestError(f"features: body ends inside {key} (truncated: {len(body)} bytes)")
        arrays[key] = np.frombuffer(body, dtype, math.prod(shapes[key]), offset).reshape(shapes[key]).astype(np.float32)
        offset += size
    if offset != len(body):
        raise RequestError(f"features: {len(body) - offset} unexpected bytes after the arrays")
    camera_spec = (lambda: camera_from_dict(header["camera"])) if "camera" in header else None
    name = header.get("name")
    return _request(None if name in (None, "") else name, camera_spec, camera, arrays)


def _feature_arrays(local, global_desc, dtype: str) -> dict[str, np.ndarray]:
    keypoints, descriptors = (local.keypoints, local.descriptors) if isinstance(local, LocalFeatures) else local
    return {"keypoints": np.ascontiguousarray(keypoints, "<f4"),
            "descriptors": np.ascontiguousarray(descriptors, dtype),
            "global": np.ascontiguousarray(np.asarray(global_desc).reshape(-1), dtype)}


def _descriptor_dtype(descriptor_dtype: str) -> str:
    dtype = {"float32": "<f4", "float16": "<f2"}.get(descriptor_dtype)
    if dtype is None:
        raise Unprocessable(f"descriptor_dtype must be float32 or float16, got {descriptor_dtype!r}")
    return dtype


def encode_safetensors(local: LocalFeatures | tuple[np.ndarray, np.ndarray], global_desc: np.ndarray,
                       camera: pycolmap.Camera, name: str = "query", descriptor_dtype: str = "float32") -> bytes:
    """Query features -> a safetensors features body (any safetensors reader opens it).
    descriptor_dtype "float16" halves the payload (descriptors and global)."""
    arrays = _feature_arrays(local, global_desc, _descriptor_dtype(descriptor_dtype))
    tags = {np.dtype("<f2"): "F16", np.dtype("<f4"): "F32"}
    header, offset = {"__metadata__": {"camera": json.dumps(camera_to_dict(camera)), "name": str(name)}}, 0
    for key in ARRAY_ORDER:
        a = arrays[key]
        header[key] = {"dtype": tags[a.dtype], "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)  # the reference writer aligns the data buffer to 8 bytes
    return b"".join([struct.pack("<Q", len(head)), head, *(arrays[k].tobytes() for k in ARRAY_ORDER)])


def encode_features(local: LocalFeatures | tuple[np.ndarray, np.ndarray], global_desc: np.ndarray,
                    camera: pycolmap.Camera, name: str = "query", descriptor_dtype: str = "float32") -> bytes:
    """Query features -> an FLF1 body (the older format; `encode_safetensors` is the published one)."""
    arrays = _feature_arrays(local, global_desc, _descriptor_dtype(descriptor_dtype))
    header = {"name": str(name), "camera": camera_to_dict(camera),
              "arrays": {k: {"dtype": a.dtype.str, "shape": list(a.shape)} for k, a in arrays.items()}}
    head = json.dumps(header).encode()
    return b"".join([MAGIC, struct.pack("<I", len(head)), head, *(arrays[k].tobytes() for k in ARRAY_ORDER)])


def features_content_type(body: bytes) -> str:
    """The content type of a body made by `encode_features` or `encode_safetensors`."""
    return FEATURES_CONTENT_TYPE if body[:4] == MAGIC else SAFETENSORS_CONTENT_TYPE


# ----------------------------------------------------------------------------- results


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None  # JSON has no NaN / Infinity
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
        "timings": {k: float(v) for k, v in result.timings.items() if math.isfinite(v)},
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
