"""FUSELOC fusion: `d = lambda * local + (1 - lambda) * trunc(global)`, and the truncations.

This is the one fusion function of the project: the codebook builders (in-memory and
distributed) and the light/heavy query side all call `fuse`, with the same `FusionConfig` and
the same `Truncation` (stored with the map as plain arrays, see `Truncation.state`), so database
and query descriptors go through exactly the same transform.

Truncations reduce a `[G]` global descriptor to the local dimension D (paper, Sec. 5.6):
`random-K` (a fixed random subset of D indices drawn with seed K; the paper's default is
`random-0`), `first`, `center`, `last` (contiguous index ranges), `gaussian` (seeded Gaussian
random projection, entries N(0, 1/D)), `pca` (the top-D principal directions of the database
global descriptors), `pcaw` (the same directions, each scaled to unit variance: PCA-whitening).

Scale: truncating an L2-normalised G-dim descriptor to D entries leaves a norm of about
sqrt(D/G) (~0.125 for 8192 -> 128), so with the paper's formula the global part weighs much
less than `1 - lambda` suggests. `global_scale="unit"` rescales the truncated global to unit
norm before mixing; `normalize` L2-normalises the inputs and/or the fused result. The paper's
reference code does neither (the defaults).
"""
from __future__ import annotations

import logging
import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from ..core.configs import config_from_dict, config_to_dict
from ..core.errors import FuseLocError, ShapeError, UnknownNameError
from ..core.shapes import check_finite, check_shape
from .global_features.base import l2_normalise

logger = logging.getLogger(__name__)

TRUNCATIONS = ("random", "first", "center", "last", "gaussian", "pca", "pcaw")
#: the truncations fitted on the database global descriptors
FITTED_TRUNCATIONS = ("pca", "pcaw")
#: pcaw whitens no direction by less than this share of the largest standard deviation
PCAW_MIN_STD = 0.01
NORMALIZE = ("none", "before", "after", "both")
GLOBAL_SCALES = ("none", "unit")


class NotFittedTruncationError(FuseLocError):
    """A truncation that is fitted on the database (pca, pcaw) was applied before `fit`."""


@dataclass(frozen=True)
class TruncationConfig:
    """Which truncation reduces global descriptors `[G]` to the local dimension D.

    `name`: one of `random`, `first`, `center`, `last`, `gaussian`, `pca`, `pcaw`, or `random-K` /
    `gaussian-K`, which carry their seed K (the paper's default is `random-0`). `seed` seeds
    `random` and `gaussian`; where the name carries K, `seed` must be left at 0 or equal K.
    """

    name: str = "random-0"
    seed: int = 0

    def __post_init__(self):
        base, seed = _parse_truncation_name(self.name)
        if seed is not None and self.seed not in (0, seed):
            raise FuseLocError(f"truncation {self.name!r} names seed {seed} but seed={self.seed}")

    @property
    def kind(self) -> str:
        """The truncation without its seed: `random`, `first`, ..."""
        return _parse_truncation_name(self.name)[0]

    @property
    def effective_seed(self) -> int:
        seed = _parse_truncation_name(self.name)[1]
        return self.seed if seed is None else seed

    @property
    def tag(self) -> str:
        """`random-0`, `gaussian-3`, `first`, `pca` (seeded ones carry their seed)."""
        return f"{self.kind}-{self.effective_seed}" if self.kind in ("random", "gaussian") else self.kind


def _parse_truncation_name(name: str) -> tuple[str, int | None]:
    m = re.fullmatch(r"(random|gaussian)-(\d+)", name)
    if m:
        return m.group(1), int(m.group(2))
    if name not in TRUNCATIONS:
        raise UnknownNameError("truncation", name, TRUNCATIONS + ("random-K", "gaussian-K"))
    return name, None


@dataclass(frozen=True)
class FusionConfig:
    """How local and global descriptors are fused. Shared by the builders, CLI, jobs and service.

    `lambda_`: weight of the local descriptor, in [0, 1]; 1.0 is the local-only ("vanilla")
        codebook, 0.0 uses the truncated global descriptor alone.
    `normalize`: L2 normalisation, `none` (paper), `before` (each local row and the truncated
        global, before mixing), `after` (each fused row), `both`.
    `global_scale`: `none` (paper) or `unit`: rescale the truncated global descriptor to unit
        norm before mixing (without touching the local descriptors), so `1 - lambda` is its
        real weight against unit-norm local descriptors.
    """

    lambda_: float = 0.5
    truncation: TruncationConfig = field(default_factory=TruncationConfig)
    normalize: str = "none"
    global_scale: str = "none"

    def __post_init__(self):
        if not (0.0 <= float(self.lambda_) <= 1.0):
            raise FuseLocError(f"lambda_ must lie in [0, 1], got {self.lambda_}")
        if self.normalize not in NORMALIZE:
            raise UnknownNameError("normalisation", self.normalize, NORMALIZE)
        if self.global_scale not in GLOBAL_SCALES:
            raise UnknownNameError("global scale", self.global_scale, GLOBAL_SCALES)
        if not isinstance(self.truncation, TruncationConfig):
            raise FuseLocError(f"truncation must be a TruncationConfig, got {type(self.truncation).__name__}")

    @property
    def tag(self) -> str:
        """Provenance string for output names: `fuse-l0.5-random-0`, `...-nafter-gunit`."""
        tag = f"fuse-l{self.lambda_:g}-{self.truncation.tag}"
        if self.normalize != "none":
            tag += f"-n{self.normalize}"
        if self.global_scale != "none":
            tag += f"-g{self.global_scale}"
        return tag

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FusionConfig":
        """Inverse of `to_dict` (e.g. from a codebook's meta)."""
        return config_from_dict(cls, d)


#: Named configurations. `paper`: the paper's formula and default lambda; `vanilla`: local only.
FUSION_PRESETS: dict[str, FusionConfig] = {
    # the default: the global descriptor PCA-whitened onto the local dimension (fitted on the
    # database), rescaled to unit norm, at lambda 0.7: the best measured for both variants on
    # the benchmark scenes (docs/ablation.md, two seeds pooled: light +7.4 points over
    # local-only, heavy +8.8). A random subset of 128 of VLAD's 8192 entries keeps little of
    # the place: by itself it retrieves the right place for a third of the blurred and dark
    # queries, the whitened projection for four fifths. The global term weighs 0.43 of the
    # local one, close to what the paper's own truncation (8448 -> 512 at lambda 0.3) gives;
    # the paper's literal formula with our 8192 -> 128 truncation weighs 0.125.
    "default": FusionConfig(lambda_=0.7, truncation=TruncationConfig("pcaw"), global_scale="unit"),
    # the previous default (random subset, unit norm, lambda 0.7): heavy level with the
    # default, light 4 points below it
    "random-unit": FusionConfig(lambda_=0.7, global_scale="unit"),
    "paper": FusionConfig(lambda_=0.5),
    "vanilla": FusionConfig(lambda_=1.0),
    "unit-global": FusionConfig(lambda_=0.5, global_scale="unit"),
    "unit-global-normalized": FusionConfig(lambda_=0.5, global_scale="unit", normalize="after"),
}


DEFAULT_FUSION = FUSION_PRESETS["default"]


def effective_global_weight(config: FusionConfig, global_dim: int, local_dim: int) -> float:
    """Expected norm of the global term over the local term's, for unit-norm inputs:
    `(1 - lambda) * |trunc(g)| / lambda`, where a subset truncation keeps `sqrt(D / G)` of an
    L2-normalised global's norm and `global_scale="unit"` (or a norm-preserving projection)
    keeps 1. 0 for the local-only codebook; inf for the global-only one."""
    lam = float(config.lambda_)
    if lam == 0.0:
        return float("inf")
    kept = 1.0 if config.global_scale == "unit" or config.truncation.kind in ("gaussian", *FITTED_TRUNCATIONS) \
        else (min(local_dim, global_dim) / global_dim) ** 0.5
    return (1.0 - lam) * kept / lam


def fusion_preset(name: str) -> FusionConfig:
    if name not in FUSION_PRESETS:
        raise UnknownNameError("fusion preset", name, FUSION_PRESETS)
    return FUSION_PRESETS[name]


# ----------------------------------------------------------------------------- truncations


class Truncation(ABC):
    """Global descriptors `[.. x G]` -> `[.. x D]` float32, deterministic given its state."""

    def __init__(self, name: str, in_dim: int, out_dim: int):
        self.name, self.in_dim, self.out_dim = name, int(in_dim), int(out_dim)

    #: True where `fit` on database global descriptors must run before `apply`
    needs_fit: bool = False

    @property
    def fitted(self) -> bool:
        return True

    def fit(self, global_descs: np.ndarray) -> "Truncation":
        """Fit on the database global descriptors `[M x G]`; a no-op where nothing is fitted."""
        return self

    def apply(self, g: np.ndarray) -> np.ndarray:
        """`[G]` or `[.. x G]` -> `[D]` or `[.. x D]` float32."""
        g = np.asarray(g, dtype=np.float32)
        if g.ndim == 0 or g.shape[-1] != self.in_dim:
            raise ShapeError(
                f"global descriptor: truncation {self.name!r} expects dimension {self.in_dim}, "
                f"got shape {list(g.shape)}"
            )
        if not self.fitted:
            raise NotFittedTruncationError(f"truncation {self.name!r} must be fitted before use")
        return np.ascontiguousarray(self._apply(g), dtype=np.float32)

    @abstractmethod
    def _apply(self, g: np.ndarray) -> np.ndarray: ...

    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild the transform, as plain arrays (no pickle)."""
        return {"name": np.array(self.name), "in_dim": np.array(self.in_dim, dtype=np.int64),
                "out_dim": np.array(self.out_dim, dtype=np.int64), **self._arrays()}

    @abstractmethod
    def _arrays(self) -> dict[str, np.ndarray]: ...

    @staticmethod
    def from_state(state: dict[str, np.ndarray]) -> "Truncation":
        """Rebuild the truncation `state()` described; applies exactly the same transform."""
        missing = [k for k in ("name", "in_dim", "out_dim") if k not in state]
        if missing:
            raise ShapeError(f"truncation state lacks {', '.join(missing)}")
        name = str(np.asarray(state["name"]))
        kind = _parse_truncation_name(name)[0]
        in_dim, out_dim = int(state["in_dim"]), int(state["out_dim"])
        if kind in ("gaussian", *FITTED_TRUNCATIONS):
            t = ProjectionTruncation(name, in_dim, out_dim)
            if "matrix" in state:
                t._set(np.asarray(state["matrix"]), state.get("mean"))
            return t
        if "indices" not in state:
            raise ShapeError(f"truncation state of {name!r} lacks indices")
        t = IndexTruncation(name, in_dim, np.asarray(state["indices"]))
        if t.out_dim != out_dim:
            raise ShapeError(f"truncation state of {name!r}: {t.out_dim} indices but out_dim {out_dim}")
        return t

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {self.in_dim} -> {self.out_dim})"


class IndexTruncation(Truncation):
    """Keeps D entries of the global descriptor: `g[..., indices]` (random, first, center, last)."""

    def __init__(self, name: str, in_dim: int, indices: np.ndarray):
        indices = np.asarray(indices, dtype=np.int64)
        check_shape(f"{name} indices", indices, (None,))
        if len(indices) and (indices.min() < 0 or indices.max() >= in_dim):
            raise ShapeError(f"{name} indices out of range [0, {in_dim})")
        super().__init__(name, in_dim, len(indices))
        self.indices = indices

    def _apply(self, g):
        return g[..., self.indices]

    def _arrays(self):
        return {"indices": self.indices}


class ProjectionTruncation(Truncation):
    """A linear map `(g - mean) @ matrix`, matrix `[G x D]` (gaussian, pca, pcaw)."""

    def __init__(self, name: str, in_dim: int, out_dim: int, matrix=None, mean=None):
        super().__init__(name, in_dim, out_dim)
        self.needs_fit = _parse_truncation_name(name)[0] in FITTED_TRUNCATIONS
        self.matrix = self.mean = None
        if matrix is not None:
            self._set(matrix, mean)

    def _set(self, matrix, mean):
        self.matrix = check_shape(f"{self.name} matrix", np.asarray(matrix, np.float32), (self.in_dim, self.out_dim))
        mean = np.zeros(self.in_dim, np.float32) if mean is None else mean
        self.mean = check_shape(f"{self.name} mean", np.asarray(mean, np.float32), (self.in_dim,))

    @property
    def fitted(self) -> bool:
        return self.matrix is not None

    def fit(self, global_descs: np.ndarray) -> "ProjectionTruncation":
        """PCA: the top-D principal directions of the database global descriptors `[M x G]`;
        `pcaw` also divides each by its standard deviation (floored at PCAW_MIN_STD of the
        largest) times sqrt(D), so every output entry has the same variance and a database
        descriptor keeps a norm of about 1.

        With M <= D there are fewer than D directions of variance; the missing components are
        zero columns (those output entries are always 0) and a warning says so.
        """
        if not self.needs_fit:
            return self
        x = np.asarray(global_descs, dtype=np.float64)
        check_shape("global descriptors", x, (None, self.in_dim))
        check_finite("global descriptors", x)
        if len(x) < 2:
            raise ShapeError(f"{self.name} truncation needs at least 2 database global descriptors, got {len(x)} "
                             "(for a map of one image, take a truncation that is not fitted: the fusion "
                             "preset random-unit)")
        mean = x.mean(axis=0)
        xc = x - mean
        if len(x) <= self.in_dim:  # thin SVD of the data, cheaper than a G x G covariance
            _, s, vt = np.linalg.svd(xc, full_matrices=False)
            comps, var = vt, s**2
        else:
            var, vecs = np.linalg.eigh(xc.T @ xc)
            order = np.argsort(var)[::-1]
            comps, var = vecs[:, order].T, var[order]
        rank = int(np.sum(var > 1e-10 * max(var.max(), 1e-30)))
        k = min(rank, self.out_dim)
        if k < self.out_dim:
            logger.warning("%s truncation: only %d directions of variance in %d descriptors; "
                           "%d of %d output entries are zero", self.name, k, len(x), self.out_dim - k, self.out_dim)
        comps = comps[:k]
        # SVD signs are arbitrary: fix them (largest entry positive) so refits agree everywhere.
        signs = np.sign(comps[np.arange(k), np.abs(comps).argmax(axis=1)])
        comps = comps * signs[:, None]
        if _parse_truncation_name(self.name)[0] == "pcaw":
            # a floor at 1 % of the largest deviation: a direction of almost no variance (two
            # near-identical database images) would otherwise be blown up into noise; a real
            # map's 128th direction keeps about 30 % of the first's, far above it
            std = np.maximum(np.sqrt(var[:k] / len(x)), PCAW_MIN_STD * np.sqrt(var[0] / len(x)))
            comps = comps / (std[:, None] * np.sqrt(self.out_dim))
        matrix = np.zeros((self.in_dim, self.out_dim), np.float64)
        matrix[:, :k] = comps.T
        self._set(matrix, mean)
        return self

    def _apply(self, g):
        return (g - self.mean) @ self.matrix

    def _arrays(self):
        return {} if self.matrix is None else {"matrix": self.matrix, "mean": self.mean}


def make_truncation(config: TruncationConfig, in_dim: int, out_dim: int) -> Truncation:
    """The truncation `config` names, from global dimension G=`in_dim` to local D=`out_dim`.

    `pca` comes back unfitted: call `.fit(database_globals [M x G])`.
    """
    G, D = int(in_dim), int(out_dim)
    if D < 1 or G < 1:
        raise ShapeError(f"truncation dimensions must be positive, got G={G}, D={D}")
    kind, seed, name = config.kind, config.effective_seed, config.tag
    if D > G and kind != "gaussian":
        raise ShapeError(
            f"truncation {name!r} cannot reduce a {G}-dim global descriptor to the local "
            f"dimension {D} (needs D <= G; gaussian projection can map up)"
        )
    if kind == "random":
        return IndexTruncation(name, G, np.random.default_rng(seed).permutation(G)[:D])
    if kind == "first":
        return IndexTruncation(name, G, np.arange(D))
    if kind == "last":
        return IndexTruncation(name, G, np.arange(G - D, G))
    if kind == "center":
        start = (G - D) // 2
        return IndexTruncation(name, G, np.arange(start, start + D))
    if kind == "gaussian":
        # Entries N(0, 1/D): the projection keeps norms on average (Johnson-Lindenstrauss).
        matrix = np.random.default_rng(seed).standard_normal((G, D)) / np.sqrt(D)
        return ProjectionTruncation(name, G, D, matrix=matrix)
    return ProjectionTruncation(name, G, D)  # pca, fitted later


# ----------------------------------------------------------------------------- fusion


def fuse(local: np.ndarray, global_truncated: np.ndarray, config: FusionConfig) -> np.ndarray:
    """Fused appearance descriptors `lambda * local + (1 - lambda) * trunc(global)`.

    local: `[N x D]` local descriptors of one or more images.
    global_truncated: `[D]` (one image's truncated global, broadcast to every row) or `[N x D]`
        (one per row, e.g. observations from several images).
    Returns `[N x D]` float32. With `normalize="none"`, `global_scale="none"` lambda = 1 returns
    the local descriptors and lambda = 0 the truncated global, exactly. Zero rows stay zero
    under normalisation.
    """
    local = np.asarray(local, dtype=np.float32)
    check_shape("local descriptors", local, (None, None))
    n, d = local.shape
    g = np.asarray(global_truncated, dtype=np.float32)
    if g.ndim == 1:
        check_shape("truncated global descriptor", g, (d,))
    else:
        check_shape("truncated global descriptors", g, (n, d))
    check_finite("truncated global descriptor", g)
    check_finite("local descriptors", local)
    if config.global_scale == "unit" or config.normalize in ("before", "both"):
        g = l2_normalise(g)
    if config.normalize in ("before", "both"):
        local = l2_normalise(local)
    lam = np.float32(config.lambda_)
    fused = lam * local + (np.float32(1.0) - lam) * g
    if fused.shape != (n, d):  # a [D] global with N = 0 rows still gives [0 x D]
        fused = np.broadcast_to(fused, (n, d))
    if config.normalize in ("after", "both"):
        fused = l2_normalise(fused)
    return np.ascontiguousarray(fused, dtype=np.float32)


@dataclass
class Fuser:
    """A FusionConfig with its (fitted) Truncation: `fuser(local [N x D], global [G]) -> [N x D]`.

    The query side rebuilds it from the codebook (`pipeline.codebook.codebook_fuser`); the builders use it so
    that both sides apply one transform.
    """

    config: FusionConfig
    truncation: Truncation

    def truncate(self, global_desc: np.ndarray) -> np.ndarray:
        """`[G]` or `[M x G]` -> `[D]` or `[M x D]`."""
        return self.truncation.apply(check_finite("global descriptor", np.asarray(global_desc, np.float32)))

    def __call__(self, local: np.ndarray, global_desc: np.ndarray) -> np.ndarray:
        """local `[N x D]`, untruncated global `[G]` (or `[N x G]`) -> `[N x D]` float32."""
        local = np.asarray(local)
        if local.ndim == 2 and local.shape[1] != self.truncation.out_dim:
            raise ShapeError(
                f"local descriptors have dimension {local.shape[1]} but truncation "
                f"{self.truncation.name!r} produces {self.truncation.out_dim}"
            )
        return fuse(local, self.truncate(global_desc), self.config)
