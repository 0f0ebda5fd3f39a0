"""Python client of the localization service (httpx).

    >>> client = LocalizationClient("http://127.0.0.1:8000")                     # doctest: +SKIP
    >>> result = client.localize_image("query.jpg", camera)                       # doctest: +SKIP
    >>> result = client.localize_features(local, global_desc, camera, variant="heavy")  # doctest: +SKIP
    >>> result.cam_from_world, result.info["map"]["version"]                      # doctest: +SKIP

Results are the pipeline's `LocalizationResult` (pose None when not localized, with the
service's reason); refused requests raise `ServiceError` with the HTTP status, message and the
request id the service logged. Features travel as safetensors (docs/wire-format.md; FLF1 with
`wire="flf1"`).
"""
from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pycolmap

from ..core.errors import FuseLocError
from ..core.features import LocalFeatures
from ..core.results import LocalizationResult
from .codec import (
    camera_to_dict,
    encode_features,
    encode_safetensors,
    features_content_type,
    result_from_dict,
)


class ServiceError(FuseLocError):
    """The service refused a request (4xx) or failed (5xx)."""

    def __init__(self, status: int, detail: str, url: str = "", request_id: str | None = None):
        self.status, self.detail, self.request_id = status, detail, request_id
        super().__init__(f"HTTP {status} from {url}: {detail}")


class LocalizationClient:
    """`url`: the service root (e.g. http://127.0.0.1:8000). Thread-safe (one httpx.Client)."""

    def __init__(self, url: str, timeout: float = 60.0):
        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "LocalizationClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check(self, response: httpx.Response) -> dict:
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except (json.JSONDecodeError, AttributeError):
                detail = response.text  # the HTTP proxy's own 408 / 503 are plain text
            raise ServiceError(response.status_code, str(detail), str(response.url),
                               response.headers.get("x-request-id"))
        return response.json()

    def health(self) -> dict:
        return self._check(self._http.get("/healthz"))

    def maps(self) -> dict:
        return self._check(self._http.get("/maps"))

    @staticmethod
    def _params(variant: str | None, version: str | None, name: str | None = None) -> dict:
        return {k: v for k, v in (("variant", variant), ("version", version), ("name", name)) if v is not None}

    def localize_image(self, image: str | Path | bytes, camera: pycolmap.Camera, name: str | None = None,
                       variant: str | None = None, version: str | None = None) -> LocalizationResult:
        """JPEG/PNG file path or bytes + its camera -> result (extraction on the server)."""
        if isinstance(image, (str, Path)):
            name = name or Path(image).name
            data = Path(image).read_bytes()
        else:
            data = bytes(image)
        kind = "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"
        files = {"image": (name or "query", data, kind)}
        form = {"camera": json.dumps(camera_to_dict(camera)), "name": name or "query"}
        response = self._http.post("/localize", params=self._params(variant, version), files=files, data=form)
        return result_from_dict(self._check(response))

    def localize_features(self, local: LocalFeatures | tuple[np.ndarray, np.ndarray], global_desc: np.ndarray,
                          camera: pycolmap.Camera, name: str = "query", variant: str | None = None,
                          version: str | None = None, descriptor_dtype: str = "float32",
                          wire: str = "safetensors") -> LocalizationResult:
        """Precomputed keypoints `[N x 2]` + descriptors `[N x D]` and global `[G]` -> result.
        wire: "safetensors" (the published format) or "flf1"."""
        if wire not in ("safetensors", "flf1"):
            raise ValueError(f"wire must be safetensors or flf1, got {wire!r}")
        encode = encode_safetensors if wire == "safetensors" else encode_features
        body = encode(local, global_desc, camera, name, descriptor_dtype)
        return self.localize_encoded(body, variant=variant, version=version)

    def localize_encoded(self, body: bytes, variant: str | None = None, version: str | None = None) -> LocalizationResult:
        """A body from `codec.encode_safetensors` or `codec.encode_features` (encode once, send
        many: load tests)."""
        response = self._http.post("/localize", params=self._params(variant, version), content=body,
                                   headers={"content-type": features_content_type(body)})
        return result_from_dict(self._check(response))
