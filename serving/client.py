"""Python client of the localization service (httpx).

    >>> client = LocalizationClient("http://127.0.0.1:8000")                     # doctest: +SKIP
    >>> result = client.localize_image("query.jpg", camera)                       # doctest: +SKIP
    >>> result = client.localize_features(local, global_desc, camera, variant="heavy")  # doctest: +SKIP
    >>> result.cam_from_world, result.info["map"]["version"]                      # doctest: +SKIP

Results are the pipeline's `LocalizationResult` (pose None when not localized, with the
service's reason); refused requests raise `ServiceError` with the HTTP status, message and the
request id the service logged. A 503 (queue full, or no map loaded yet) is retried after its
Retry-After, up to `retries` times: the service sheds load at once instead of queueing without
bound, so a burst of requests is expected to meet a few of them. Features travel as
safetensors (docs/wire-format.md; FLF1 with `wire="flf1"`).
"""
from __future__ import annotations

import json
import logging
import math
import time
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

log = logging.getLogger(__name__)

#: a Retry-After longer than this is waited as this long (a client must not stall on a bad header)
MAX_RETRY_WAIT_S = 10.0


class ServiceError(FuseLocError):
    """The service refused a request (4xx) or failed (5xx)."""

    def __init__(self, status: int, detail: str, url: str = "", request_id: str | None = None):
        self.status, self.detail, self.request_id = status, detail, request_id
        super().__init__(f"HTTP {status} from {url}: {detail}")


def retry_wait_s(response: httpx.Response) -> float:
    """Seconds a 503 asks the client to wait (Retry-After in seconds; 1 when absent or not a
    number, e.g. an HTTP date), capped at MAX_RETRY_WAIT_S."""
    try:
        wait = float(response.headers.get("retry-after", "1"))
    except ValueError:
        return 1.0
    return 1.0 if math.isnan(wait) else min(max(wait, 0.0), MAX_RETRY_WAIT_S)


class LocalizationClient:
    """`url`: the service root (e.g. http://127.0.0.1:8000). Thread-safe (one httpx.Client).
    `retries`: how many times a 503 is retried after its Retry-After (0: never)."""

    def __init__(self, url: str, timeout: float = 60.0, retries: int = 3):
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.url = url.rstrip("/")
        self.retries = retries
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

    def _request(self, method: str, path: str, **kwargs) -> dict:
        """One call, its 503s retried; the last answer is checked like any other."""
        retried = 0
        while True:
            response = self._http.request(method, path, **kwargs)
            if response.status_code != 503 or retried == self.retries:
                return self._check(response)
            retried += 1
            wait = retry_wait_s(response)
            log.info("%s %s: 503 (%s), retry %d of %d in %.1f s", method, path, response.text[:120].strip(),
                     retried, self.retries, wait)
            time.sleep(wait)

    def health(self) -> dict:
        """The service's state; a loading service raises its 503 at once (a probe, not retried)."""
        return self._check(self._http.get("/healthz"))

    def maps(self) -> dict:
        return self._request("GET", "/maps")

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
        return result_from_dict(self._request("POST", "/localize", params=self._params(variant, version),
                                              files=files, data=form))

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
        return result_from_dict(self._request("POST", "/localize", params=self._params(variant, version),
                                              content=body, headers={"content-type": features_content_type(body)}))
