"""The localization service: a Ray Serve deployment with a FastAPI ingress.

    POST /localize?variant=light|heavy&version=v000002&camera=...&name=...
        body: precomputed features as `application/x-safetensors` (the published format,
        docs/wire-format.md) or `application/x-fuseloc-features` (FLF1, serving.codec); or an
        image (`image/jpeg`, `image/png`) with `?camera=MODEL+W+H+params...`; or
        multipart/form-data with exactly one `image` or `features` part, a `camera` field
        (JSON or the hloc line form) and an optional `name`.
        -> JSON LocalizeResponse (serving.models): pose (cam_from_world qvec_wxyz + tvec, camera
        centre), localized, reason, match/inlier counts, timings, map name and version.
    GET /healthz (HealthResponse), GET /maps (MapsResponse: versions, what a client computes,
    limits); OpenAPI schema at /openapi.json (every status code with its body), docs at /docs.

Each replica loads one codebook version (serving.maps.load_map: FAISS index built once,
networks loaded once) and validates every request before heavy work (serving.validation,
serving.codec): refusals are 4xx `ErrorResponse`s with a message; an exception that still
escapes is answered 500 with the request id (logged with its traceback, never sent), and
counted (`internal_errors` in /healthz, the `fuseloc_internal_errors` Serve metric). Time is
bounded per request: the body must arrive within body_timeout_s (408), RANSAC-PnP iterations
are capped so that PnP fits pnp_budget_s and its answer comes within it (`estimate_within_budget`),
a features request carries at most twice the
keypoints the map was built with, and the proxy answers 503 + Retry-After beyond
max_queued_requests waiting requests and 408 after request_timeout_s.

The codebook search runs in dynamic batches (`@serve.batch`). A hot swap (new user_config, or a
newly published version with follow_latest) builds the new map beside the old one and then
swaps one reference: requests already admitted finish on the map they started with. A version
that fails to load is refused: the replica keeps serving the newest version that loads,
/healthz reports the refused one and its error, and it is retried with a growing back-off;
a (re)starting replica likewise loads the newest version that loads.

    >>> url = deploy(ServeConfig(map="stores/city"))    # after ray.init  # doctest: +SKIP
"""
# No `from __future__ import annotations`: Serve ships the class by value, and FastAPI must see
# real annotation objects (a string "Request" would not resolve and become a query parameter).
import asyncio
import copy
import io
import json
import logging
import re
import time
import uuid
from dataclasses import dataclass, replace
from typing import Literal

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from ray import serve
from ray.exceptions import TaskCancelledError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from ..core.errors import (
    ConfigError,
    FuseLocError,
    ImageReadError,
    ShapeError,
    UnknownNameError,
)
from ..pipeline.codebook import recorded_feature_config, recorded_global_config
from ..pipeline.localize import FusedQuery, failure
from ..pipeline.pose import camera_to_poselib
from ..storage.images import decode_image
from .codec import (
    FEATURE_CONTENT_TYPES,
    FEATURES_CONTENT_TYPE,
    IMAGE_CONTENT_TYPES,
    SAFETENSORS_CONTENT_TYPE,
    ClientDisconnected,
    Conflict,
    PayloadTooLarge,
    RequestError,
    RequestTimeout,
    Unprocessable,
    UnsupportedMediaType,
    decode_features,
    decode_flf1,
    decode_safetensors,
    parse_camera,
    result_to_dict,
)
from . import runtime
from .config import DEPLOYMENT_NAME, ServeConfig, deployment_options, http_options, to_serve_config
from .maps import LoadedMap, is_store, load_map, published_versions
from .models import (
    ClientRequirements,
    ErrorResponse,
    GlobalDescriptorSpec,
    HealthResponse,
    Limits,
    LocalFeatureSpec,
    LocalizeResponse,
    MapDescription,
    MapsResponse,
    Refusal,
)
from .validation import MAX_CAMERA_TEXT, NAME_PATTERN, VERSION_PATTERN, camera_models, check_name

logger = logging.getLogger(__name__)

#: A features request may carry this many times the keypoints per image the map was built with
#: (every shipped extractor cuts its output to max_keypoints; the margin is for other clients).
KEYPOINTS_PER_MAP_KEYPOINT = 2
#: Seconds of PoseLib RANSAC per correspondence and iteration used to turn pnp_budget_s into an
#: iteration cap. Measured 6.4-8.9 ns on the 2-core test machine with nothing else running
#: (256-16,384 random correspondences); 20 ns leaves ~3x for a loaded machine. At the default
#: 2 s budget every query with at most 1,000 matches keeps PoseLib's 100,000-iteration cap.
PNP_SECONDS_PER_CORRESPONDENCE = 2e-8
#: Seconds a client should wait before retrying a 503 (no map loaded yet, queue full).
RETRY_AFTER_S = 1
#: Back-off of a refused version: the first retry after 4 poll intervals, doubling, at most this.
MAX_REFUSAL_BACKOFF_S = 600.0
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


class SafeJSONResponse(JSONResponse):
    """JSON with every non-ASCII character escaped and NaN refused: nothing a client sends can
    make the response unwritable (a lone surrogate in a name used to raise UnicodeEncodeError)."""

    def render(self, content) -> bytes:
        return json.dumps(content, ensure_ascii=True, allow_nan=False, separators=(",", ":")).encode("ascii")


api = FastAPI(
    title="FuseLoc localization service",
    description="Visual localization by direct 2D-3D matching against a FUSELOC codebook "
                "(fused local + global descriptors). Wire format: docs/wire-format.md.",
    version="1",
    default_response_class=SafeJSONResponse,
)


# ----------------------------------------------------------------------------- errors


def request_id(scope) -> str:
    """The request's id: the X-Request-ID the Serve proxy sets (or a fresh one if unusable)."""
    for key, value in scope.get("headers") or ():
        if key == b"x-request-id":
            text = value.decode("latin-1")
            if _REQUEST_ID.match(text):
                return text
    return uuid.uuid4().hex


def _error(status: int, error: str, detail: str, rid: str | None, headers: dict | None = None) -> SafeJSONResponse:
    body = ErrorResponse(error=error, detail=detail[:2000], request_id=rid).model_dump()
    return SafeJSONResponse(status_code=status, content=body, headers=headers)


def internal_error(scope, exc: BaseException) -> SafeJSONResponse:
    """A 500 for an exception nothing refused: logged with its traceback and request id, counted,
    and answered without either traceback or exception text."""
    rid = request_id(scope)
    runtime.COUNTERS["internal_errors"] += 1
    metric = runtime.COUNTERS["metric"]
    if metric is not None:
        metric.inc()
    logger.error("internal error answering request %s (%s %s)", rid, scope.get("method"), scope.get("path"),
                 exc_info=(type(exc), exc, exc.__traceback__))
    return _error(500, "InternalError", f"internal error; the service logged it under request id {rid}", rid)


class InternalErrorGuard:
    """ASGI middleware: any exception that escapes the routes becomes `internal_error`."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def guarded_send(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, guarded_send)
        except Exception as exc:  # noqa: BLE001 (the point: nothing escapes to the client)
            if started:
                logger.error("internal error after the response started (request %s)", request_id(scope),
                             exc_info=(type(exc), exc, exc.__traceback__))
                return
            await internal_error(scope, exc)(scope, receive, send)


api.add_middleware(InternalErrorGuard)


def _status(error: FuseLocError) -> int | None:
    """HTTP status of an error caused by the request (None: the service's own failure)."""
    from ..storage.codebook_store import VersionNotFound

    if isinstance(error, RequestError):
        return error.status
    if isinstance(error, VersionNotFound):
        return 404
    if isinstance(error, (ShapeError, UnknownNameError, ConfigError)):
        return 422
    if isinstance(error, ImageReadError):
        return 400
    return None


@api.exception_handler(FuseLocError)
async def _fuseloc_error(request: Request, error: FuseLocError):
    status = _status(error)
    if status is None:  # e.g. a store that cannot be read: not the client's fault
        return internal_error(request.scope, error)
    # a body cut off (408) or refused (413) may still be arriving: close the connection after the answer
    close = ({"Connection": "close"} if isinstance(error, (RequestTimeout, PayloadTooLarge, ClientDisconnected))
             else None)
    return _error(status, type(error).__name__, str(error), request_id(request.scope), close)


@api.exception_handler(RequestValidationError)
async def _validation_error(request: Request, error: RequestValidationError):
    parts = []
    for e in error.errors()[:5]:
        where = ".".join(str(x) for x in e.get("loc", ()))
        got = f" (got {ascii(e['input'])[:60]})" if "input" in e and e["input"] is not None else ""
        parts.append(f"{where}: {e.get('msg', 'invalid')}{got}")
    return _error(422, "Unprocessable", "; ".join(parts) or "invalid request", request_id(request.scope))


@api.exception_handler(StarletteHTTPException)
async def _http_error(request: Request, error: StarletteHTTPException):
    from http import HTTPStatus

    try:
        phrase = HTTPStatus(error.status_code).phrase.replace(" ", "")
    except ValueError:
        phrase = "HTTPError"
    return _error(error.status_code, phrase, str(error.detail), request_id(request.scope), error.headers)


# ----------------------------------------------------------------------------- request parts


async def read_body(request: Request, limit: int, timeout_s: float = 30.0) -> bytes:
    """The request body, refused (413) as soon as it passes `limit` bytes and cut off (408)
    unless all of it arrives within `timeout_s`."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and len(declared) < 20 and int(declared) > limit:
        raise PayloadTooLarge(f"request body of {declared} bytes exceeds the limit of {limit} bytes")

    async def receive() -> bytes:
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"request body exceeds the limit of {limit} bytes")
            chunks.append(chunk)
        return b"".join(chunks)

    try:
        return await asyncio.wait_for(receive(), timeout_s)
    except asyncio.TimeoutError:
        raise RequestTimeout(f"the request body did not arrive within {timeout_s:g} s") from None
    except (ClientDisconnect, TaskCancelledError):
        # behind Ray Serve's proxy a hang-up mid-body surfaces as the proxy's receive task cancelled
        raise ClientDisconnected("the client closed the connection before its body arrived") from None


def probe_image(data: bytes, config: ServeConfig) -> tuple[int, int]:
    """(width, height) from the image header alone, checked against the limits before the
    pixels are decoded."""
    from PIL import Image

    if not data:
        raise RequestError("empty request body: expected JPEG or PNG bytes")
    try:
        with Image.open(io.BytesIO(data)) as im:
            fmt, (w, h) = im.format, im.size
    except Image.DecompressionBombError as e:
        raise PayloadTooLarge(f"image too large: {e}") from None
    except Exception as e:  # noqa: BLE001 (PIL raises many kinds on hostile bytes: all mean "not an image")
        raise ImageReadError("<request body>", str(e)[:200] or type(e).__name__) from None
    if fmt not in ("JPEG", "PNG"):
        raise UnsupportedMediaType(f"image format {fmt} is not accepted: send JPEG or PNG")
    if max(w, h) > config.max_image_side or w * h > config.max_image_pixels:
        raise PayloadTooLarge(f"image of {w} x {h} exceeds the limits ({config.max_image_side} px per side, "
                              f"{config.max_image_pixels} pixels)")
    return w, h


def _decode_pixels(image: bytes):
    try:
        return decode_image(image, "<request body>")
    except FuseLocError:
        raise
    except Exception as e:  # noqa: BLE001 (a decoder failing on hostile bytes is the client's 400)
        raise ImageReadError("<request body>", str(e)[:200] or type(e).__name__) from None


MULTIPART_PARTS = ("image", "features", "camera", "name")


async def _parse_multipart(request: Request, body: bytes):
    """-> ({"image"|"features": bytes}, camera text | None, name | None); every part at most once."""
    from starlette.formparsers import MultiPartException, MultiPartParser

    async def once():
        yield body

    try:
        form = await MultiPartParser(request.headers, once(), max_files=2, max_fields=8).parse()
    except MultiPartException as e:
        raise RequestError(f"malformed multipart body: {e}") from None
    try:
        keys = [k for k, _ in form.multi_items()]
        twice = sorted({k for k in keys if keys.count(k) > 1 and k in MULTIPART_PARTS})
        if twice:
            raise RequestError(f"multipart body: part(s) {', '.join(twice)} sent more than once; send each once")
        values = {}
        for key in MULTIPART_PARTS:
            part = form.get(key)
            if part is not None:
                values[key] = await part.read() if hasattr(part, "read") else str(part).encode("utf-8", "replace")
    finally:
        await form.close()
    texts = {}
    for key in ("camera", "name"):
        if key in values:
            try:
                texts[key] = values.pop(key).decode("utf-8")
            except UnicodeDecodeError:
                raise RequestError(f"multipart body: the {key} field is not UTF-8 text") from None
    return values, texts.get("camera"), texts.get("name")


def _once(request: Request, keys=("variant", "version", "camera", "name")) -> None:
    twice = [k for k in keys if len(request.query_params.getlist(k)) > 1]
    if twice:
        raise RequestError(f"query parameter(s) {', '.join(twice)} given more than once")


def _one_of(what: str, a, b):
    if a is not None and b is not None:
        raise RequestError(f"{what} given twice (query parameter and form field); send one")
    return a if a is not None else b


# ----------------------------------------------------------------------------- budgets


def pnp_iteration_cap(num_matches: int, budget_s: float) -> int:
    """RANSAC iterations whose cost fits `budget_s` for `num_matches` correspondences."""
    return max(1, round(budget_s / PNP_SECONDS_PER_CORRESPONDENCE) // max(num_matches, 1))


def budgeted_localizer(localizer, num_matches: int, budget_s: float):
    """(localizer, cap): `localizer` itself when its RANSAC already fits the budget, else a
    shallow copy (same index and codebook) whose PoseConfig is capped, and the cap."""
    pose = localizer.config.pose
    cap = pnp_iteration_cap(num_matches, budget_s)
    if cap >= pose.max_iterations:
        return localizer, None
    capped = copy.copy(localizer)
    capped.config = localizer.config.replace(pose=replace(pose, max_iterations=cap,
                                                           min_iterations=min(pose.min_iterations, cap)))
    return capped, cap


async def estimate_within_budget(localizer, query: FusedQuery, matches, budget_s: float):
    """RANSAC-PnP of one query, answered within `budget_s`: iterations capped so that PoseLib's
    work fits the budget at PNP_SECONDS_PER_CORRESPONDENCE (`budgeted_localizer`), and, should
    the machine be slower than that, a not-localized result when the budget runs out (the
    capped RANSAC then finishes in its thread, its answer dropped)."""
    n = 0 if matches is None else len(matches.rows)
    estimator, cap = budgeted_localizer(localizer, n, budget_s)
    t = time.perf_counter()
    work = asyncio.ensure_future(asyncio.to_thread(estimator.estimate_fused, query, matches))
    work.add_done_callback(lambda f: f.cancelled() or f.exception())  # never an unretrieved exception
    try:
        result = await asyncio.wait_for(asyncio.shield(work), budget_s)
    except asyncio.TimeoutError:
        timings = {**query.timings, "pose": time.perf_counter() - t}
        if matches is not None:
            timings["search"] = matches.search_time
        result = failure(query.name, localizer.variant, f"RANSAC-PnP did not finish within its {budget_s:g} s budget "
                         f"({n} matches)", num_matches=n, timings=timings, info=dict(query.info))
    if cap is not None:
        result.info["pnp_max_iterations"] = cap
    return result


def keypoint_cap(state: LoadedMap, config: ServeConfig) -> int:
    """Keypoints a features request may carry: the service's max_keypoints, and at most
    KEYPOINTS_PER_MAP_KEYPOINT x the keypoints per image the map's extractor was run with."""
    feature = _recorded(state)[0]
    if feature is None:
        return config.max_keypoints
    return min(config.max_keypoints, KEYPOINTS_PER_MAP_KEYPOINT * feature.max_keypoints)


def _recorded(state: LoadedMap):
    """(FeatureConfig | None, GlobalConfig | None) the map records (cached on the state)."""
    cached = getattr(state, "_recorded_configs", None)
    if cached is None:
        try:
            cached = (recorded_feature_config(state.codebook), recorded_global_config(state.codebook))
        except FuseLocError:
            cached = (None, None)
        state._recorded_configs = cached
    return cached


def client_requirements(state: LoadedMap, config: ServeConfig) -> ClientRequirements:
    feature, global_ = _recorded(state)
    light = state.localizers["light"]
    local = LocalFeatureSpec(
        name=feature.name if feature else str((state.codebook.meta.get("local_features") or {}).get("name", "unknown")),
        tag=feature.tag if feature else None,
        max_keypoints=feature.max_keypoints if feature else None,
        resize_max=feature.resize_max if feature else None,
        detection_threshold=feature.detection_threshold if feature else None,
        custom_weights=bool(feature and feature.weights),
        descriptor_dim=state.codebook.dim)
    gconfig = {}
    if global_ is not None:
        from ..core.configs import config_to_dict

        gconfig = {k: v for k, v in config_to_dict(global_).items()
                   if k not in ("weights", "hub_repo", "hub_source", "device") and not isinstance(v, dict)}
    glob = GlobalDescriptorSpec(name=global_.name if global_ else None, config=gconfig,
                                fitted_state=bool(state.codebook.global_state), dim=light.fuser.truncation.in_dim)
    return ClientRequirements(local_features=local, global_descriptor=glob, max_keypoints=keypoint_cap(state, config),
                              camera_models=camera_models(), content_types=[*FEATURE_CONTENT_TYPES,
                                                                            *IMAGE_CONTENT_TYPES,
                                                                            "multipart/form-data"],
                              images=state.encoder is not None)


def service_limits(config: ServeConfig) -> Limits:
    return Limits(max_body_bytes=config.max_body_bytes, max_keypoints=config.max_keypoints,
                  max_image_side=config.max_image_side, max_image_pixels=config.max_image_pixels,
                  body_timeout_s=config.body_timeout_s, request_timeout_s=config.request_timeout_s,
                  pnp_budget_s=config.pnp_budget_s, max_ongoing_requests=config.max_ongoing_requests,
                  max_queued_requests=config.max_queued_requests)


# ----------------------------------------------------------------------------- OpenAPI

_LOADING = {"Retry-After": str(RETRY_AFTER_S)}
_RETRY_AFTER_HEADER = {"Retry-After": {"description": "seconds to wait before retrying",
                                       "schema": {"type": "string", "pattern": "^[0-9]+$"}}}


def _responses(*codes: int, ok=None) -> dict:
    what = {400: "malformed request (body, camera, multipart parts, duplicate parameters)",
            404: "unknown map version", 408: "the body did not arrive within body_timeout_s, or the request "
            "exceeded request_timeout_s (text/plain from the HTTP proxy)", 409: "the version asked for is "
            "published but not the one served", 413: "body, image or keypoints over the limits",
            415: "content type not accepted", 422: "well-formed but unusable (dimensions, camera, variant, name)",
            500: "internal error: logged under the request id", 503: "no map loaded yet, or too many requests "
            "queued (text/plain from the HTTP proxy); retry after Retry-After seconds"}
    out = {c: {"model": ErrorResponse, "description": what[c]} for c in codes}
    if ok is not None:
        out[503] = {"model": ok, "description": "no map loaded yet (status loading); retry after Retry-After seconds"}
    return out


def _text_alternative(response: dict) -> None:
    response.setdefault("content", {})["text/plain"] = {"schema": {"type": "string"}}


def build_openapi(config: ServeConfig | None = None) -> dict:
    """The schema FastAPI generates, plus what it cannot know: the request body's media types and
    their limits, the proxy's text/plain 408/503, Retry-After, and this service's limits."""
    from fastapi.openapi.utils import get_openapi

    if config is None and runtime.SCHEMA["schema"] is not None:
        return runtime.SCHEMA["schema"]
    config = config or runtime.SCHEMA["config"] or ServeConfig()
    schema = get_openapi(title=api.title, version=api.version, description=api.description, routes=api.routes)
    limits = service_limits(config).model_dump()
    schema["info"]["x-fuseloc-limits"] = limits
    schema["info"]["description"] += (
        f" Limits: bodies up to {config.max_body_bytes} bytes arriving within {config.body_timeout_s:g} s; "
        f"features requests with at most {config.max_keypoints} keypoints and at most "
        f"{KEYPOINTS_PER_MAP_KEYPOINT} x the map's keypoints per image (GET /maps: client.max_keypoints); images up "
        f"to {config.max_image_side} px per side and {config.max_image_pixels} pixels; RANSAC-PnP capped to "
        f"{config.pnp_budget_s:g} s per request; {config.request_timeout_s:g} s per request end to end; beyond "
        f"{config.max_ongoing_requests} requests per replica and {config.max_queued_requests} queued, 503 with "
        "Retry-After.")
    camera_desc = ("camera intrinsics: JSON {model, width, height, params} or the hloc form 'MODEL WIDTH HEIGHT "
                   "params...' (COLMAP models " + ", ".join(camera_models()) + "); focal lengths 0.05-50 x the "
                   "longer side, principal point inside the image")
    binary = {"type": "string", "format": "binary", "maxLength": config.max_body_bytes}
    features = {**binary, "description": "safetensors (docs/wire-format.md): tensors keypoints [N x 2], "
                                         "descriptors [N x D], global [G]; __metadata__ camera (JSON) and name"}
    name_field = {"type": "string", "pattern": NAME_PATTERN}
    camera_field = {"type": "string", "maxLength": MAX_CAMERA_TEXT, "description": camera_desc}
    form = {"oneOf": [
        {"type": "object", "title": "image", "additionalProperties": False, "required": ["image", "camera"],
         "properties": {"image": {**binary, "description": "JPEG or PNG"}, "camera": camera_field, "name": name_field}},
        {"type": "object", "title": "features", "additionalProperties": False, "required": ["features"],
         "properties": {"features": {**binary, "description": "a safetensors or FLF1 features body"},
                        "camera": camera_field, "name": name_field}}],
        "description": "exactly one of image (with camera) or features; every part at most once"}
    op = schema["paths"]["/localize"]["post"]
    op["requestBody"] = {"required": True, "content": {
        SAFETENSORS_CONTENT_TYPE: {"schema": features},
        FEATURES_CONTENT_TYPE: {"schema": {**binary, "description": "FLF1 (serving.codec): b'FLF1', uint32 header "
                                                                    "length, JSON header, raw arrays"}},
        **{t: {"schema": {**binary, "description": "the query image; needs the camera query parameter"}}
           for t in IMAGE_CONTENT_TYPES},
        "multipart/form-data": {"schema": form},
    }}
    for path_item in schema["paths"].values():
        for operation in path_item.values():
            for code, response in operation.get("responses", {}).items():
                if code in ("408", "503", "500"):
                    _text_alternative(response)  # the proxy's own answers are plain text
                if code == "503":
                    response["headers"] = _RETRY_AFTER_HEADER
    runtime.SCHEMA["schema"] = schema
    return schema


api.openapi = build_openapi


# ----------------------------------------------------------------------------- batching


@dataclass
class _Job:
    """One admitted request on its way through the batch: the map it started on."""

    state: LoadedMap
    variant: str
    query: FusedQuery
    enqueued: float


# (Helpers the deployment class uses are defined above it: Serve serialises the class when
# the decorator runs.)
def _run_batch(jobs: list[_Job]) -> list:
    """The codebook search of one dynamic batch, one index call per (map, variant) group ->
    per job `(FusedMatches | None, seconds queued)` or the exception for that query, in order.
    RANSAC-PnP is not done here: each request runs its own (`estimate_fused`), so a query
    answers as soon as its pose is done instead of after the whole batch's."""
    now = time.perf_counter()
    out: list = [None] * len(jobs)
    groups: dict[tuple[int, str], list[int]] = {}
    for i, job in enumerate(jobs):
        groups.setdefault((id(job.state), job.variant), []).append(i)
    for rows in groups.values():
        localizer = jobs[rows[0]].state.localizers[jobs[rows[0]].variant]
        try:
            results = localizer.search_fused([jobs[i].query for i in rows])
        except Exception:  # noqa: BLE001 (isolate the failing query; the others still get answers)
            results = []
            for i in rows:
                try:
                    results.append(localizer.search_fused([jobs[i].query])[0])
                except Exception as e:  # noqa: BLE001 (re-raised in that query's request)
                    results.append(e)
        for i, r in zip(rows, results):
            out[i] = r if isinstance(r, Exception) else (r, now - jobs[i].enqueued)
    return out


def _single_threaded() -> None:
    """One torch / FAISS thread per replica (several threads per replica made extraction ~10x
    slower on a loaded two-core machine; scale with replicas instead)."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    import faiss

    faiss.omp_set_num_threads(1)


def _describe(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"[:1000]


@serve.deployment(name=DEPLOYMENT_NAME)
@serve.ingress(api)
class LocalizationService:
    """One replica. The map arrives through `reconfigure(user_config)` (always set by build_app)."""

    def __init__(self, config: dict):
        self.config = ServeConfig.from_dict(config)
        runtime.SCHEMA.update(config=self.config, schema=None)
        _single_threaded()
        self._state: LoadedMap | None = None
        self._local_cache: dict = {}
        self._swap_lock = asyncio.Lock()
        self._follower: asyncio.Task | None = None
        self._refused: dict[str, dict] = {}  # version -> error, time, failures, retry time
        self._refused_map: str | None = None
        self._match_batch.set_max_batch_size(self.config.max_batch_size)
        self._match_batch.set_batch_wait_timeout_s(self.config.batch_wait_timeout_s)
        try:
            from ray.serve.metrics import Counter

            runtime.COUNTERS["metric"] = Counter("fuseloc_internal_errors",
                                          description="requests answered 500 (internal error), by replica")
        except Exception:  # noqa: BLE001 (metrics are an extra; the count in /healthz stays)
            logger.warning("the fuseloc_internal_errors metric is not available", exc_info=True)

    # ------------------------------------------------------------------ map lifecycle

    async def reconfigure(self, user_config: dict) -> None:
        """Hot swap: build the new map in a worker thread while requests keep being served,
        then replace the reference in one assignment. Without a pinned version, the newest
        published version that loads is served."""
        self.config = self.config.with_user_config(user_config)
        if self.config.version is not None:
            await self._load_pinned(self.config.version)
        else:
            await self._load_newest_good()
        if self.config.follow_latest and self.config.version is None and is_store(self.config.map):
            if self._follower is None or self._follower.done():
                self._follower = asyncio.get_running_loop().create_task(self._follow_latest())

    def _swap(self, state: LoadedMap) -> None:
        current, self._state = self._state, state  # admitted requests keep their reference to the old map
        logger.info("serving %s version %s (was %s)", state.name, state.version,
                    None if current is None else current.version)

    def _current(self, config: ServeConfig) -> LoadedMap | None:
        state = self._state
        return state if state is not None and state.path == str(config.map) else None

    async def _load_pinned(self, version: str) -> None:
        async with self._swap_lock:
            config = self.config
            current = self._current(config)
            if current is not None and current.version == version:
                return
            self._swap(await asyncio.to_thread(load_map, config.replace(version=version), self._local_cache))

    def _refuse(self, version: str, error: BaseException) -> None:
        previous = self._refused.get(version, {})
        failures = previous.get("failures", 0) + 1
        backoff = min(self.config.poll_interval_s * 2 ** (failures + 1), MAX_REFUSAL_BACKOFF_S)
        now = time.time()
        self._refused[version] = {"error": _describe(error), "refused_at": now, "failures": failures,
                                  "retry_at": now + backoff}
        logger.error("refusing version %s of %s (serving %s): %s", version, self.config.map,
                     None if self._state is None else self._state.version, _describe(error),
                     exc_info=(type(error), error, error.__traceback__))

    async def _load_newest_good(self) -> None:
        """Serve the newest published version that loads (never an older one than served now).
        Versions that fail to load are refused, reported by /healthz and retried after a
        back-off; with nothing loaded and nothing loadable, raise naming every refusal."""
        async with self._swap_lock:
            config = self.config
            if self._refused_map != str(config.map):
                self._refused, self._refused_map = {}, str(config.map)
            versions = await asyncio.to_thread(published_versions, config.map)
            current = self._current(config)
            floor = versions.index(current.version) if current is not None and current.version in versions else -1
            for version in reversed(versions[floor + 1:]):
                refusal = self._refused.get(version)
                if refusal is not None and time.time() < refusal["retry_at"]:
                    continue
                try:
                    state = await asyncio.to_thread(load_map, config.replace(version=version), self._local_cache)
                except Exception as e:  # noqa: BLE001 (any failure refuses that version, whatever it was)
                    self._refuse(version, e)
                    continue
                self._swap(state)
                newer = set(versions[versions.index(version) + 1:])
                self._refused = {v: r for v, r in self._refused.items() if v in newer}
                return
            if current is None:
                refused = "; ".join(f"{v}: {r['error']}" for v, r in self._refused.items()) or "none published"
                raise FuseLocError(f"no version of {config.map} could be loaded ({refused})")

    async def _follow_latest(self) -> None:
        while self.config.follow_latest and self.config.version is None:
            await asyncio.sleep(self.config.poll_interval_s)
            try:
                await self._load_newest_good()
            except Exception:  # noqa: BLE001 (keep serving the loaded version; retry next poll)
                logger.exception("following the latest version of %s failed", self.config.map)

    def check_health(self) -> None:
        if self._state is None:
            raise RuntimeError("no map loaded")

    # ------------------------------------------------------------------ HTTP API

    @api.get("/healthz", response_model=HealthResponse, responses=_responses(500, ok=HealthResponse))
    async def healthz(self):
        state = self._state
        now = time.time()
        refused = [Refusal(version=v, error=r["error"], refused_at=r["refused_at"],
                           retry_in_s=max(0.0, r["retry_at"] - now)) for v, r in sorted(self._refused.items())]
        if state is None:
            body = HealthResponse(status="loading", refused=refused, internal_errors=runtime.COUNTERS["internal_errors"])
            return SafeJSONResponse(status_code=503, content=body.model_dump(), headers=_LOADING)
        return HealthResponse(status="degraded" if refused else "ok", map=state.name, version=state.version,
                              variants=sorted(state.localizers), refused=refused,
                              internal_errors=runtime.COUNTERS["internal_errors"])

    @api.get("/maps", response_model=MapsResponse, responses=_responses(500, 503))
    async def maps(self, request: Request):
        state = self._state
        if state is None:
            return _error(503, "Loading", "no map loaded yet", request_id(request.scope), _LOADING)
        versions = await asyncio.to_thread(published_versions, state.path)
        summary = state.summary()
        return MapsResponse(maps=[MapDescription(
            name=state.name, kind="store" if is_store(state.path) else "npz", versions=versions,
            latest=versions[-1] if versions else None, serving=summary,
            client=client_requirements(state, self.config), limits=service_limits(self.config))])

    @api.post("/localize", response_model=LocalizeResponse,
              responses=_responses(400, 404, 408, 409, 413, 415, 422, 500, 503))
    async def localize(self, request: Request,
                       variant: Literal["light", "heavy"] | None = Query(
                           None, description="light or heavy (default: the service's)"),
                       version: str | None = Query(None, pattern=VERSION_PATTERN,
                                                   description="map version that must answer"),
                       camera: str | None = Query(None, max_length=MAX_CAMERA_TEXT,
                                                  description="camera intrinsics, 'MODEL WIDTH HEIGHT params...' or "
                                                              "JSON (image bodies; features bodies may carry them)"),
                       name: str | None = Query(None, pattern=NAME_PATTERN,
                                                description="query name echoed in the response")):
        t0 = time.perf_counter()
        state = self._state  # captured once: this request finishes on this map, whatever swaps
        if state is None:
            return _error(503, "Loading", "no map loaded yet", request_id(request.scope), _LOADING)
        _once(request)
        await self._check_version(state, version)
        variant = variant or self.config.variant
        localizer = state.localizers.get(variant)
        if localizer is None:
            raise Unprocessable(f"variant {variant!r} is not available for map {state.name} {state.version}; "
                                f"available: {', '.join(sorted(state.localizers))}")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        accepted = (*FEATURE_CONTENT_TYPES, *IMAGE_CONTENT_TYPES, "multipart/form-data")
        if ctype not in accepted:
            raise UnsupportedMediaType(f"content type {ascii(ctype)[:60] if ctype else '(none)'} is not accepted; "
                                       f"send {', '.join(accepted)}")
        body = await read_body(request, self.config.max_body_bytes, self.config.body_timeout_s)
        if not body:
            raise RequestError("empty request body")
        cap = keypoint_cap(state, self.config)
        timings = {}
        t = time.perf_counter()
        if ctype == SAFETENSORS_CONTENT_TYPE:
            req = decode_safetensors(body, cap, camera)
        elif ctype == FEATURES_CONTENT_TYPE:
            req = decode_flf1(body, cap, camera)
        elif ctype in IMAGE_CONTENT_TYPES:
            req = None
            image = body
        else:
            parts, form_camera, form_name = await _parse_multipart(request, body)
            if ("image" in parts) == ("features" in parts):
                raise RequestError("multipart body: send exactly one of the parts 'image' and 'features'")
            camera = _one_of("camera", camera, form_camera)
            name = _one_of("name", name, form_name)
            if name is not None:
                check_name(name, "name")
            req = decode_features(parts["features"], cap, camera) if "features" in parts else None
            image = parts.get("image")
        if req is not None:
            query_camera, local, global_desc, name = req.camera, req.local, req.global_desc, name or req.name
            timings["decode"] = time.perf_counter() - t
        else:
            local, global_desc, query_camera, extract_timings = await self._extract(state, image, camera)
            timings.update(extract_timings)
            name = name or "query"
        camera_to_poselib(query_camera)  # unsupported models fail here (422), not inside a batch
        query = localizer.fuse_query(local, global_desc, query_camera, name)
        query.timings = {**timings, **query.timings}
        searched = await self._match_batch(_Job(state, variant, query, time.perf_counter()))
        if isinstance(searched, Exception):
            raise searched
        matches, queued = searched
        result = await estimate_within_budget(localizer, query, matches, self.config.pnp_budget_s)
        result.timings["queue"] = queued
        result.timings["total"] = time.perf_counter() - t0
        return result_to_dict(result, state.name, state.version)

    async def _check_version(self, state: LoadedMap, version: str | None) -> None:
        if version is None or version == state.version:
            return
        from ..storage.codebook_store import VersionNotFound

        known = await asyncio.to_thread(published_versions, state.path)
        if version not in known:
            raise VersionNotFound(f"map {state.name} has no version {version!r}; published: "
                                  f"{', '.join(known[-10:]) or 'none'}")
        raise Conflict(f"map {state.name} version {version} is published but this service serves {state.version}")

    async def _extract(self, state: LoadedMap, image: bytes, camera_text: str | None):
        if state.encoder is None:
            raise Unprocessable(f"images are not accepted: {state.no_extraction_reason}")
        camera = parse_camera(camera_text or "")  # missing intrinsics: 400 before any decoding
        w, h = probe_image(image, self.config)
        if (camera.width, camera.height) != (w, h):
            raise Unprocessable(f"camera is {camera.width} x {camera.height} but the image is {w} x {h}")
        t = time.perf_counter()
        pixels = await asyncio.to_thread(_decode_pixels, image)
        t_decode = time.perf_counter() - t
        encoded = await asyncio.to_thread(state.encoder.encode, pixels)
        return encoded.local, encoded.global_desc, camera, {"decode": t_decode, **encoded.timings}

    # ------------------------------------------------------------------ dynamic batching

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.005)
    async def _match_batch(self, jobs: list[_Job]) -> list:
        """One codebook search per (map, variant) group of the batch (`_run_batch`), in a thread
        so the event loop keeps admitting requests."""
        return await asyncio.to_thread(_run_batch, jobs)


def build_app(args: dict):
    """Serve application builder (`import_path: fuseloc.serving.app:build_app`); args:
    {"config": ServeConfig.to_dict()}."""
    if "config" not in args:
        raise ConfigError("fuseloc.serving.app:build_app needs args: {config: {...ServeConfig fields...}}")
    config = ServeConfig.from_dict(dict(args["config"]))
    return LocalizationService.options(**deployment_options(config)).bind(config.to_dict())


def deploy(config: ServeConfig, timeout_s: float = 180.0) -> str:
    """Run the service on the connected Ray cluster: start Serve on config.host:port with its
    timeouts (`http_options`) unless it runs already, deploy `build_app` with exactly the
    options `to_serve_config(config)` writes for a cluster (`deployment_options`), and wait until
    it is RUNNING. Returns the URL. Deploying again with another map/version (user_config)
    hot-swaps it in the running replicas."""
    to_serve_config(config)  # refuses an incomplete config before anything starts
    serve.start(http_options=http_options(config))
    serve.run(build_app({"config": config.to_dict()}), name=config.app_name, route_prefix=config.route_prefix,
              blocking=False)
    wait_running(config.app_name, timeout_s)
    return config.url


def wait_running(app_name: str, timeout_s: float = 180.0) -> None:
    """Until the Serve application is RUNNING (after a deploy or a config update)."""
    deadline = time.monotonic() + timeout_s
    status = None
    while time.monotonic() < deadline:
        app = serve.status().applications.get(app_name)
        status = None if app is None else str(app.status)
        if status is not None and status.endswith("DEPLOY_FAILED"):
            raise FuseLocError(f"serve application {app_name} failed to deploy: {app.message}")
        if status is not None and status.endswith("RUNNING") and all(
                str(d.status).endswith("HEALTHY") for d in app.deployments.values()):
            return
        time.sleep(0.25)
    raise FuseLocError(f"serve application {app_name} not running after {timeout_s:.0f} s (status {status})")
