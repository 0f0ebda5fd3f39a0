"""The codebook data model: one fused descriptor and one 3D point per map point.

Every builder (the reference builder, the Ray build, map updates) produces a `Codebook` whose
`meta` is written by `pipeline.codebook.codebook_meta`, and every consumer reads it back
through `pipeline.query_encoder.QueryEncoder` (docs/codebook-format.md lists the keys).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import FuseLocError, ShapeError
from .shapes import check_shape

CODEBOOK_FORMAT = "fuseloc-codebook"
CODEBOOK_VERSION = 1


class CodebookError(FuseLocError, ValueError):
    """The inputs cannot make a codebook: empty map, points without observations, features or
    global descriptors that do not belong to the model."""


@dataclass
class Codebook:
    """One fused descriptor and one 3D point per map point, plus what the query side needs.

    point_ids: `[P]` int64 pycolmap point3D ids, increasing.
    xyz: `[P x 3]` float64 world coordinates (pycolmap's precision).
    descriptors: `[P x D]` float16, `sums / counts` computed in float32 then rounded.
    sums: `[P x D]` float32 per-point sums of fused descriptors; counts: `[P]` int32 number of
        observations (track length), so means can be updated incrementally.
    db_image_names: `[M]` str, database images in pycolmap image-id order.
    db_global: `[M x G]` float32 untruncated database global descriptors (heavy variant), kept
        in float32 so the query side fuses exactly what the builder fused.
    truncation_state: `Truncation.state()` (plain arrays).
    global_state: the global descriptor's fitted model (e.g. a VLAD vocabulary), plain arrays.
    meta: JSON-able: format/version, `fusion` (FusionConfig.to_dict()), `truncation`,
        `local_features` and `global_descriptor` (name/tag/config), `num_observations`.
    """

    point_ids: np.ndarray
    xyz: np.ndarray
    descriptors: np.ndarray
    sums: np.ndarray
    counts: np.ndarray
    db_image_names: np.ndarray
    db_global: np.ndarray
    truncation_state: dict[str, np.ndarray] = field(default_factory=dict)
    global_state: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.validate()

    def validate(self) -> "Codebook":
        """Shapes and dtypes agree with each other (ShapeError otherwise)."""
        p = len(self.point_ids)
        check_shape("point_ids", self.point_ids, (p,))
        check_shape("xyz", self.xyz, (p, 3))
        check_shape("descriptors", self.descriptors, (p, None))
        check_shape("sums", self.sums, self.descriptors.shape)
        check_shape("counts", self.counts, (p,))
        m = len(self.db_image_names)
        check_shape("db_image_names", self.db_image_names, (m,))
        check_shape("db_global", self.db_global, (m, None))
        for name, arr, dtype in [("point_ids", self.point_ids, np.int64), ("xyz", self.xyz, np.float64),
                                 ("descriptors", self.descriptors, np.float16), ("sums", self.sums, np.float32),
                                 ("counts", self.counts, np.int32), ("db_global", self.db_global, np.float32)]:
            if arr.dtype != dtype:
                raise ShapeError(f"codebook {name}: expected {np.dtype(dtype)}, got {arr.dtype}")
        if self.db_image_names.dtype.kind != "U":
            raise ShapeError(f"codebook db_image_names: expected str, got {self.db_image_names.dtype}")
        return self

    @property
    def num_points(self) -> int:
        return len(self.point_ids)

    @property
    def dim(self) -> int:
        return self.descriptors.shape[1]

    def mean_descriptors(self) -> np.ndarray:
        """`[P x D]` float32 means from the sums (the unrounded codebook)."""
        return self.sums / self.counts[:, None].astype(np.float32)
