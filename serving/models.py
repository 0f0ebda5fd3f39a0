"""The service's response bodies as pydantic models: FastAPI validates every answer against them
and the OpenAPI schema lists them for every status code (docs/wire-format.md)."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Variant = Literal["light", "heavy"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorResponse(_Model):
    """Every refusal (4xx) and failure (5xx) the service itself answers."""

    error: str = Field(description="error class, e.g. PayloadTooLarge, Unprocessable, InternalError")
    detail: str = Field(description="what was wrong, in words")
    request_id: str | None = Field(None, description="the X-Request-ID of the request (logged on the server)")


class CamFromWorld(_Model):
    qvec_wxyz: list[float] = Field(min_length=4, max_length=4, description="rotation quaternion, w first")
    tvec: list[float] = Field(min_length=3, max_length=3)


class Pose(_Model):
    cam_from_world: CamFromWorld = Field(description="world -> camera (x_cam = R X + t), COLMAP convention")
    camera_center: list[float] = Field(min_length=3, max_length=3, description="-R^T t, world coordinates")


class MapRef(_Model):
    name: str
    version: str


class LocalizeResponse(_Model):
    name: str
    localized: bool
    reason: str = Field(description="why the query was not localized (empty when it was)")
    variant: Variant
    pose: Pose | None
    num_matches: int
    num_inliers: int
    timings: dict[str, float] = Field(description="seconds per stage (decode, extract, search, pose, queue, total)")
    map: MapRef
    info: dict[str, Any] = Field(description="diagnostics: index kind, keypoints, retrieval, RANSAC statistics, "
                                             "pnp_max_iterations when the time budget capped RANSAC")


class Refusal(_Model):
    version: str
    error: str
    refused_at: float = Field(description="UNIX time of the last failed load")
    retry_in_s: float = Field(description="seconds until the follower tries this version again")


class HealthResponse(_Model):
    status: Literal["ok", "degraded", "loading"] = Field(
        description="ok: serving the newest loadable version; degraded: serving, but a newer published "
                    "version was refused (see `refused`); loading: no map yet (HTTP 503)")
    map: str | None = None
    version: str | None = None
    variants: list[Variant] = []
    refused: list[Refusal] = []
    internal_errors: int = Field(0, description="requests this replica answered with 500 since it started")


class LocalFeatureSpec(_Model):
    name: str = Field(description="the extractor (README: Local features), e.g. sift, aliked-n16, xfeat")
    tag: str | None = None
    max_keypoints: int | None = Field(None, description="keypoints per image the map was built with")
    resize_max: int | None = Field(None, description="longest image side fed to the extractor (None: full size)")
    detection_threshold: float | None = None
    custom_weights: bool = Field(False, description="the map used its own weights file for this extractor")
    descriptor_dim: int
    keypoints: str = "original-image pixels, COLMAP convention: the top-left pixel's centre is (0.5, 0.5)"


class GlobalDescriptorSpec(_Model):
    name: str | None = Field(None, description="e.g. vlad, gem, megaloc (README: Global descriptors)")
    config: dict[str, Any] = {}
    fitted_state: bool = Field(False, description="the descriptor needs the map's fitted state (e.g. a VLAD "
                                                 "vocabulary), which is part of the map, not of the request")
    dim: int


class ClientRequirements(_Model):
    """What a client computes itself to send features instead of an image."""

    local_features: LocalFeatureSpec
    global_descriptor: GlobalDescriptorSpec
    max_keypoints: int = Field(description="keypoints a features request may carry")
    camera_models: list[str]
    content_types: list[str]
    descriptor_dtypes: list[str] = ["F16", "F32", "F64"]
    images: bool = Field(description="whether the service also extracts features from images itself")


class Limits(_Model):
    max_body_bytes: int
    max_keypoints: int
    max_image_side: int
    max_image_pixels: int
    body_timeout_s: float
    request_timeout_s: float
    pnp_budget_s: float
    max_ongoing_requests: int
    max_queued_requests: int


class ServingSummary(_Model):
    version: str
    num_points: int
    dim: int
    global_dim: int
    variants: list[Variant]
    index: str
    extraction: bool
    loaded_at: float


class MapDescription(_Model):
    name: str
    kind: Literal["store", "npz"]
    versions: list[str]
    latest: str | None
    serving: ServingSummary
    client: ClientRequirements
    limits: Limits


class MapsResponse(_Model):
    maps: list[MapDescription]
