"""The localization service: a Ray Serve deployment with a FastAPI ingress.

    POST /localize?variant=light|heavy&version=v000002
        body: `application/x-fuseloc-features` (serving.codec: keypoints [N x 2], local
        descriptors [N x D], global [G], camera in the header), or an image (`image/jpeg`,
        `image/png`) with `?camera=MODEL+W+H+params...`, or multipart/form-data with an
        `image` (or `features`) part and a `camera` field (JSON or the hloc line form).
        -> JSON: pose (cam_from_world qvec_wxyz + tvec, camera centre), localized, reason,
        match/inlier counts, timings, map name and version.
    GET /healthz, GET /maps; OpenAPI schema at /openapi.json, docs at /docs.

Each replica loads one codebook version (serving.maps.load_map: FAISS index built once,
networks loaded once), validates every request before heavy work (413 / 415 / 422 / 400 with a
message; a replica never crashes on input), and searches the codebook in dynamic batches
(`@serve.batch`). A hot swap (new user_config, or a newly published version with
follow_latest) builds the new map beside the old one and then swaps one reference: requests
already admitted finish on the map they started with.

    >>> url = deploy(ServeConfig(map="stores/city"))    # after ray.init / serve.start  # doctest: +SKIP
"""
# No `from __future__ import annotations`: Serve ships the class by value, and FastAPI must see
# real annotation objects (a string "Request" would not resolve and become a query parameter).
import asyncio
import io
import logging
import time
from dataclasses import dataclass

from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse
from ray import serve

from ..core.errors import (
    ConfigError,
    FormatError,
    FuseLocError,
    ImageReadError,
    ShapeError,
    UnknownNameError,
)
from ..pipeline.localize import FusedQuery
from ..pipeline.pose import camera_to_poselib
from ..storage.images import decode_image
from .codec import (
    FEATURES_CONTENT_TYPE,
    IMAGE_CONTENT_TYPES,
    Conflict,
    PayloadTooLarge,
    RequestError,
    Unprocessable,
    UnsupportedMediaType,
    decode_features,
    parse_camera,
    result_to_dict,
)
from .config import DEPLOYMENT_NAME, ServeConfig, deployment_options, to_serve_config
from .maps import LoadedMap, is_store, latest_version, load_map, published_versions

logger = logging.getLogger(__name__)

api = FastAPI(
    title="FuseLoc localization service",
    description="Visual localization by direct 2D-3D matching against a FUSELOC codebook "
                "(fused local + global descriptors).",
    version="1",
)

_LOCALIZE_BODY = {
    "required": True,
    "content": {
        FEATURES_CONTENT_TYPE: {"schema": {"type": "string", "format": "binary",
                                           "description": "serving.codec.encode_features: b'FLF1', uint32 header "
                                                          "length, JSON header (name, camera, arrays), raw "
                                                          "little-endian keypoints [N x 2] f4, descriptors [N x D] "
                                                          "f2/f4, global [G] f2/f4"}},
        **{t: {"schema": {"type": "string", "format": "binary"}} for t in IMAGE_CONTENT_TYPES},
        "multipart/form-data": {"schema": {
            "type": "object", "required": ["camera"],
            "properties": {"image": {"type": "string", "format": "binary"},
                           "features": {"type": "string", "format": "binary"},
                           "camera": {"type": "string", "description": "JSON {model, width, height, params} "
                                                                       "or 'MODEL WIDTH HEIGHT params...'"},
                           "name": {"type": "string"}}}},
    },
}


def _status(error: Exception) -> int:
    from ..storage.codebook_store import VersionNotFound

    if isinstance(error, RequestError):
        return error.status
    if isinstance(error, VersionNotFound):
        return 404
    if isinstance(error, (ShapeError, UnknownNameError, ConfigError)):
        return 422
    if isinstance(error, (ImageReadError, FormatError)):
        return 400
    return 400


@api.exception_handler(FuseLocError)
async def _fuseloc_error(request: Request, error: FuseLocError):
    return JSONResponse(status_code=_status(error), content={"error": type(error).__name__, "detail": str(error)})


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, refused (413) as soon as it passes `limit` bytes."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"request body of {declared} bytes exceeds the limit of {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"request body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def probe_image(data: bytes, config: ServeConfig) -> tuple[int, int]:
    """(width, height) from the image header alone, checked against the limits before the
    pixels are decoded."""
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise RequestError("empty request body: expected JPEG or PNG bytes")
    try:
        with Image.open(io.BytesIO(data)) as im:
            fmt, (w, h) = im.format, im.size
    except Image.DecompressionBombError as e:
        raise PayloadTooLarge(f"image too large: {e}") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise ImageReadError("<request body>", str(e) or type(e).__name__) from None
    if fmt not in ("JPEG", "PNG"):
        raise UnsupportedMediaType(f"image format {fmt} is not accepted: send JPEG or PNG")
    if max(w, h) > config.max_image_side or w * h > config.max_image_pixels:
        raise PayloadTooLarge(f"image of {w} x {h} exceeds the limits ({config.max_image_side} px per side, "
                              f"{config.max_image_pixels} pixels)")
    return w, h


async def _parse_multipart(request: Request, body: bytes):
    from starlette.formparsers import MultiPartException, MultiPartParser

    async def once():
        yield body

    try:
        form = await MultiPartParser(request.headers, once(), max_files=2, max_fields=8).parse()
    except MultiPartException as e:
        raise RequestError(f"malformed multipart body: {e}") from None
    parts = {}
    for key in ("image", "features"):
        part = form.get(key)
        if part is not None:
            parts[key] = await part.read() if hasattr(part, "read") else str(part).encode()
    camera, name = form.get("camera"), form.get("name")
    return parts, (None if camera is None else str(camera)), (None if name is None else str(name))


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
                except FuseLocError as e:
                    results.append(e)
                except Exception as e:  # noqa: BLE001
                    logger.exception("query %s failed", jobs[i].query.name)
                    results.append(RuntimeError(f"internal error localizing {jobs[i].query.name}: {e}"))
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


@serve.deployment(name=DEPLOYMENT_NAME)
@serve.ingress(api)
class LocalizationService:
    """One replica. The map arrives through `reconfigure(user_config)` (always set by build_app)."""

    def __init__(self, config: dict):
        self.config = ServeConfig.from_dict(config)
        _single_threaded()
        self._state: LoadedMap | None = None
        self._local_cache: dict = {}
        self._swap_lock = asyncio.Lock()
        self._follower: asyncio.Task | None = None
        self._match_batch.set_max_batch_size(self.config.max_batch_size)
        self._match_batch.set_batch_wait_timeout_s(self.config.batch_wait_timeout_s)

    # ------------------------------------------------------------------ map lifecycle

    async def reconfigure(self, user_config: dict) -> None:
        """Hot swap: build the new map in a worker thread while requests keep being served,
        then replace the reference in one assignment."""
        self.config = self.config.with_user_config(user_config)
        await self._load_if_changed(self.config.version)
        if self.config.follow_latest and self.config.version is None and is_store(self.config.map):
            if self._follower is None or self._follower.done():
                self._follower = asyncio.get_running_loop().create_task(self._follow_latest())

    async def _load_if_changed(self, version: str | None) -> None:
        async with self._swap_lock:
            config = self.config
            current = self._state
            if version is None:
                version = await asyncio.to_thread(latest_version, config.map)
            if current is not None and current.path == str(config.map) and current.version == version:
                return
            state = await asyncio.to_thread(load_map, config.replace(version=version), self._local_cache)
            self._state = state  # the swap: admitted requests keep their reference to the old map
            logger.info("serving %s version %s (was %s)", state.name, state.version,
                        None if current is None else current.version)

    async def _follow_latest(self) -> None:
        while self.config.follow_latest and self.config.version is None:
            await asyncio.sleep(self.config.poll_interval_s)
            try:
                await self._load_if_changed(None)
            except Exception:  # noqa: BLE001 (keep serving the loaded version; retry next poll)
                logger.exception("following the latest version of %s failed", self.config.map)

    def check_health(self) -> None:
        if self._state is None:
            raise RuntimeError("no map loaded")

    # ------------------------------------------------------------------ HTTP API

    @api.get("/healthz")
    async def healthz(self) -> dict:
        state = self._state
        if state is None:
            return JSONResponse(status_code=503, content={"status": "loading"})
        return {"status": "ok", "map": state.name, "version": state.version, "variants": sorted(state.localizers)}

    @api.get("/maps")
    async def maps(self) -> dict:
        state = self._state
        if state is None:
            return JSONResponse(status_code=503, content={"status": "loading"})
        versions = await asyncio.to_thread(published_versions, state.path)
        return {"maps": [{"name": state.name, "path": state.path, "kind": "store" if is_store(state.path) else "npz",
                          "versions": versions, "latest": versions[-1] if versions else None,
                          "serving": state.summary()}]}

    @api.post("/localize", openapi_extra={"requestBody": _LOCALIZE_BODY})
    async def localize(self, request: Request,
                       variant: str | None = Query(None, description="light or heavy (default: the service's)"),
                       version: str | None = Query(None, description="map version that must answer"),
                       camera: str | None = Query(None, description="raw image bodies: 'MODEL WIDTH HEIGHT params...'"),
                       name: str | None = Query(None, description="query name echoed in the response")) -> dict:
        t0 = time.perf_counter()
        state = self._state  # captured once: this request finishes on this map, whatever swaps
        if state is None:
            return JSONResponse(status_code=503, content={"error": "Loading", "detail": "no map loaded yet"})
        await self._check_version(state, version)
        variant = variant or self.config.variant
        localizer = state.localizers.get(variant)
        if localizer is None:
            raise Unprocessable(f"variant {variant!r} is not available for map {state.name} {state.version}; "
                                f"available: {', '.join(sorted(state.localizers))}")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype not in (FEATURES_CONTENT_TYPE, *IMAGE_CONTENT_TYPES, "multipart/form-data"):
            raise UnsupportedMediaType(f"content type {ctype or '(none)'!r} is not accepted; send "
                                       f"{FEATURES_CONTENT_TYPE}, {', '.join(IMAGE_CONTENT_TYPES)} or multipart/form-data")
        body = await read_body(request, self.config.max_body_bytes)
        if not body:
            raise RequestError("empty request body")
        image = features = None
        if ctype == FEATURES_CONTENT_TYPE:
            features = body
        elif ctype in IMAGE_CONTENT_TYPES:
            image = body
        else:
            parts, form_camera, form_name = await _parse_multipart(request, body)
            image, features = parts.get("image"), parts.get("features")
            camera, name = form_camera if form_camera is not None else camera, form_name or name
            if (image is None) == (features is None):
                raise RequestError("multipart body: send exactly one of the parts 'image' and 'features'")
        timings = {}
        if features is not None:
            t = time.perf_counter()
            req = decode_features(features, self.config.max_keypoints)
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
        result = await asyncio.to_thread(localizer.estimate_fused, query, matches)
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
        pixels = await asyncio.to_thread(decode_image, image, "<request body>")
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
    """Run the service on the connected Ray cluster: start Serve on config.host:port unless it
    runs already, deploy `build_app` with exactly the options `to_serve_config(config)` writes
    for a cluster (`deployment_options`), and wait until it is RUNNING. Returns the URL.
    Deploying again with another map/version (user_config) hot-swaps it in the running replicas."""
    to_serve_config(config)  # refuses an incomplete config before anything starts
    serve.start(http_options={"host": config.host, "port": config.port})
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
