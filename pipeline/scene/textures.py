"""Textures of the embedded scene: photographs bundled with scikit-image, procedural facades and
materials, mip-mapped sampling, and anti-aliased procedural ground.

Every facade design is a texture at a fixed density (`texels_per_m`) that covers one whole facade,
so two buildings with the same design look identical (the perceptual aliasing the method is about)
while no pattern repeats exactly inside one facade: windows get individual content, and a fine grain
is added over everything. Textures are stored as uint8 `[H x W x 4]` (RGB albedo + night emission).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import ndimage

from ...core.errors import MissingDependencyError
from ...storage.images import read_image

log = logging.getLogger(__name__)

# skimage.data images shipped inside the wheel (no pooch download); checked against 0.26.
# (hubble_deep_field and colorwheel are bundled too, but mostly black: flat where they are used)
COLOUR_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "retina")
GRAY_PHOTOS = ("brick", "camera", "coins", "grass", "gravel", "moon", "page", "text")


# files inside skimage/data, read with PIL directly (skimage.io's imageio import is slow)
_PHOTO_FILES = {"colorwheel": "color.png", "motorcycle": "motorcycle_left.png", "rocket": "rocket.jpg",
                "hubble_deep_field": "hubble_deep_field.jpg", "retina": "retina.jpg"}


@lru_cache(maxsize=None)
def photo(name: str) -> np.ndarray:
    """A bundled scikit-image photograph as `[H x W x 3]` float32 in [0, 1]."""
    import skimage.data

    path = Path(skimage.data.__file__).parent / _PHOTO_FILES.get(name, f"{name}.png")
    if not path.is_file():
        raise MissingDependencyError(f"scikit-image's bundled image {path.name} is missing (reinstall scikit-image)")
    return np.ascontiguousarray(read_image(path).astype(np.float32) / 255.0)


def all_colour_photos() -> tuple[str, ...]:
    return COLOUR_PHOTOS + ("motorcycle",)


# ----------------------------------------------------------------------------------------------
# Texture-space helpers (used while generating textures, at texel resolution)


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float, wrap: bool = False) -> np.ndarray:
    """Gaussian-filtered white noise with unit standard deviation, `[H x W]` float32. Wide
    filters run on a coarser grid that is then upsampled (same look, a fraction of the work)."""
    if sigma >= 4 and not wrap:
        f = sigma / 2.0
        small = (max(2, int(np.ceil(shape[0] / f))), max(2, int(np.ceil(shape[1] / f))))
        n = ndimage.gaussian_filter(rng.standard_normal(small, dtype=np.float32), 2.0, mode="reflect")
        n = resize(n[..., None], shape)[..., 0]
    else:
        n = rng.standard_normal(shape, dtype=np.float32)
        if sigma > 0:
            n = ndimage.gaussian_filter(n, sigma, mode="wrap" if wrap else "reflect")
    s = n.std()
    return n / s if s > 0 else n


def lowfreq_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth noise with features of about `cell` texels, cheap for large cells: `[H x W]`."""
    gh, gw = max(2, int(np.ceil(shape[0] / cell)) + 1), max(2, int(np.ceil(shape[1] / cell)) + 1)
    g = rng.standard_normal((gh, gw, 1), dtype=np.float32)
    return resize(g, shape)[..., 0]


def resize(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize `[h x w x C]` float32 to `shape` (h, w); PIL's bilinear filter widens its support
    when shrinking, so downsizing photos does not alias."""
    from PIL import Image

    chans = [
        np.asarray(Image.fromarray(np.ascontiguousarray(img[..., c], dtype=np.float32), mode="F").resize(
            (int(shape[1]), int(shape[0])), Image.BILINEAR))
        for c in range(img.shape[2])
    ]
    return np.stack(chans, axis=2)


def photo_crop(rng: np.random.Generator, name: str, shape: tuple[int, int], zoom_range=(0.6, 1.0)) -> np.ndarray:
    """A random crop of a bundled photo resized to `shape` (`[h x w x 3]`)."""
    im = photo(name)
    H, W = im.shape[:2]
    aspect = shape[1] / shape[0]
    frac = rng.uniform(*zoom_range)
    ch = int(min(H, W / aspect) * frac)
    cw = int(ch * aspect)
    ch, cw = max(ch, 4), max(cw, 4)
    y0 = int(rng.integers(0, max(1, H - ch + 1)))
    x0 = int(rng.integers(0, max(1, W - cw + 1)))
    return resize(im[y0 : y0 + ch, x0 : x0 + cw], shape)


# ----------------------------------------------------------------------------------------------
# Mip-mapped textures


@dataclass
class MipTexture:
    """A texture pyramid, every level stored in one flat array so a lookup gathers all pixels at
    once, whatever level each needs. `texels`: `[T x C]` uint8, level 0 first (rows of `shapes[0]`),
    then the smaller levels; `shapes`: (h, w) per level. `wrap`: tiles (materials) or clamps
    (facade designs, which cover one facade exactly)."""

    texels: np.ndarray
    shapes: tuple
    wrap: bool

    @classmethod
    def build(cls, img: np.ndarray, wrap: bool) -> "MipTexture":
        """`img`: `[H x W x C]` float in [0, 1]."""
        levels = [np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)]
        cur = img.astype(np.float32)
        while min(cur.shape[:2]) > 1:
            h, w = cur.shape[:2]
            if h % 2 or w % 2:  # edge-pad odd sizes so 2x2 averaging covers everything
                cur = np.pad(cur, ((0, h % 2), (0, w % 2), (0, 0)), mode="wrap" if wrap else "edge")
            cur = 0.25 * (cur[0::2, 0::2] + cur[1::2, 0::2] + cur[0::2, 1::2] + cur[1::2, 1::2])
            levels.append(np.clip(cur * 255.0 + 0.5, 0, 255).astype(np.uint8))
        texels = np.concatenate([lev.reshape(-1, lev.shape[2]) for lev in levels])
        return cls(texels, tuple(lev.shape[:2] for lev in levels), wrap)

    def __post_init__(self):
        self.texels = np.ascontiguousarray(self.texels)
        # per-level lookup tables, indexed by each pixel's level
        self._h = np.array([s[0] for s in self.shapes], np.int64)
        self._w = np.array([s[1] for s in self.shapes], np.int64)
        self._offset = np.concatenate([[0], np.cumsum(self._h * self._w)[:-1]])
        # RGBA texels as one uint32 each: a single 1-D gather fetches all four channels
        self._packed = self.texels.view(np.uint32)[:, 0] if self.texels.shape[1] == 4 else None

    def __getstate__(self):  # pickle the texels only; the lookup tables are rebuilt
        return {"texels": self.texels, "shapes": self.shapes, "wrap": self.wrap}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.__post_init__()

    @property
    def levels(self) -> list[np.ndarray]:
        """The pyramid as `[h x w x C]` views."""
        return [self.texels[o : o + h * w].reshape(h, w, -1) for o, (h, w) in zip(self._offset, self.shapes)]

    @property
    def shape(self) -> tuple[int, int]:
        return self.shapes[0]

    def sample(self, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup. u, v: `[N]` level-0 texel coordinates (texel centres at +0.5);
        lod: `[N]` log2 of the pixel footprint in texels. Returns `[C x N]` float32 in [0, 1]
        (channels first, so the arithmetic runs over contiguous rows)."""
        top = len(self.shapes) - 1
        lod = np.clip(lod, 0.0, float(top))
        l0 = np.floor(lod).astype(np.int64)
        f = (lod - l0).astype(np.float32)
        out = self._bilinear(l0, u, v)
        # blend with the next level where the footprint lies between two levels; magnified
        # pixels (lod clipped to 0) and the coarsest level need one level only
        i = np.flatnonzero(f > 0)
        if len(i):
            fi = f[i]
            out[:, i] = out[:, i] * (1 - fi) + self._bilinear(l0[i] + 1, u[i], v[i]) * fi
        return out * (1.0 / 255.0)

    def _bilinear(self, lev: np.ndarray, u, v) -> np.ndarray:
        """Bilinear lookup of `[N]` pixels, each in its own level `lev`: `[C x N]` float32 0-255."""
        H0, W0 = self.shapes[0]
        h, w = self._h[lev], self._w[lev]
        x = u * (w / W0) - 0.5
        y = v * (h / H0) - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0).astype(np.float32)
        fy = (y - y0).astype(np.float32)
        x0 = x0.astype(np.int64)
        y0 = y0.astype(np.int64)
        if self.wrap:
            xa, xb, ya, yb = x0 % w, (x0 + 1) % w, y0 % h, (y0 + 1) % h
        else:
            xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
            ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
        row_a = self._offset[lev] + ya * w
        row_b = self._offset[lev] + yb * w
        gx = 1 - fx
        top = self._fetch(row_a + xa) * gx + self._fetch(row_a + xb) * fx
        bot = self._fetch(row_b + xa) * gx + self._fetch(row_b + xb) * fx
        return top * (1 - fy) + bot * fy

    def _fetch(self, idx: np.ndarray) -> np.ndarray:
        """Texels at flat indices `idx`, channels first: `[C x N]` float32 (0-255)."""
        if self._packed is not None:  # one uint32 gather, then split into channel rows
            texels = self._packed[idx].view(np.uint8).reshape(len(idx), 4)
        else:
            texels = self.texels[idx]
        return np.ascontiguousarray(texels.T, dtype=np.float32)


# ----------------------------------------------------------------------------------------------
# Procedural materials (tileable, for side walls and roofs) and facade designs

WALL_PALETTE = np.array(
    [
        [0.78, 0.72, 0.62], [0.70, 0.55, 0.45], [0.85, 0.82, 0.74], [0.60, 0.62, 0.64],
        [0.74, 0.64, 0.50], [0.55, 0.40, 0.33], [0.82, 0.76, 0.58], [0.66, 0.70, 0.66],
        [0.88, 0.86, 0.82], [0.58, 0.48, 0.42], [0.72, 0.60, 0.60], [0.62, 0.66, 0.74],
    ],
    np.float32,
)


def _tile_to(img: np.ndarray, shape: tuple[int, int], rng: np.random.Generator, scale: float) -> np.ndarray:
    """Tile a (grey) photo over `shape` after rescaling it by `scale`, starting at a random offset."""
    h, w = img.shape[:2]
    small = resize(img, (max(8, int(h * scale)), max(8, int(w * scale))))
    sh, sw = small.shape[:2]
    oy, ox = int(rng.integers(0, sh)), int(rng.integers(0, sw))
    reps = (int(np.ceil((shape[0] + oy) / sh)), int(np.ceil((shape[1] + ox) / sw)), 1)
    return np.tile(small, reps)[oy : oy + shape[0], ox : ox + shape[1]]


def wall_material(rng: np.random.Generator, shape: tuple[int, int], tpm: float, wrap: bool = False) -> np.ndarray:
    """A wall surface `[H x W x 3]` in [0, 1]: brick, stone, plaster, panels or siding, tinted and
    weathered; multi-scale noise keeps it from being flat or exactly periodic."""
    H, W = shape
    kind = rng.choice(["brick", "stone", "plaster", "panels", "siding"], p=[0.3, 0.15, 0.25, 0.15, 0.15])
    colour = WALL_PALETTE[rng.integers(len(WALL_PALETTE))] * rng.uniform(0.85, 1.1, 3).astype(np.float32)
    fine = smooth_noise(rng, shape, 0.7, wrap)
    mid = smooth_noise(rng, shape, 0.15 * tpm, wrap)
    if kind in ("brick", "stone"):
        src = photo("brick" if kind == "brick" else "gravel")[..., 0]
        # the brick photo shows ~ 10 courses over 512 px: scale so a course is ~ 7-9 cm
        scale = (0.08 * tpm * 10 / 512) * rng.uniform(0.8, 1.25) * (1.0 if kind == "brick" else 2.0)
        base = _tile_to(src[..., None], shape, rng, scale)[..., 0]
        base = (base - base.mean()) / (base.std() + 1e-6)
        lum = 1.0 + 0.22 * base + 0.04 * fine + 0.06 * mid
    elif kind == "plaster":
        lum = 1.0 + 0.05 * fine + 0.08 * mid + 0.05 * smooth_noise(rng, shape, 0.04 * tpm, wrap)
    elif kind == "panels":
        pw, ph = rng.uniform(1.2, 3.0) * tpm, rng.uniform(0.8, 1.6) * tpm
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        pid = (np.floor(yy / ph) * 7919 + np.floor(xx / pw)).astype(np.int64)
        shade = np.random.default_rng(int(rng.integers(1 << 31))).uniform(-0.06, 0.06, pid.max() + 1)[pid]
        joint = (np.minimum(yy % ph, xx % pw) < max(1.0, 0.02 * tpm)).astype(np.float32)
        lum = 1.0 + shade + 0.04 * fine + 0.06 * mid - 0.35 * joint
    else:  # horizontal boards
        bh = rng.uniform(0.12, 0.25) * tpm
        yy = np.arange(H, dtype=np.float32)[:, None]
        board = (yy % bh) / bh
        lum = 1.0 - 0.18 * (board > 0.88) - 0.06 * board + 0.05 * fine + 0.05 * mid
        lum = np.broadcast_to(lum, shape)
    weather = 1.0 + 0.07 * lowfreq_noise(rng, shape, 2.5 * tpm)
    streaks = resize(smooth_noise(rng, (max(2, H // 16), W), 1.0)[..., None], shape)[..., 0]
    lum = lum * weather * (1.0 - 0.04 * np.clip(streaks, -2, 2))
    return np.clip(lum[..., None] * colour, 0, 1).astype(np.float32)


def make_material(seed: int, kind: str, size: int, tpm: float) -> np.ndarray:
    """A tileable `[size x size x 4]` material (walls or roof); emission channel is zero."""
    rng = np.random.default_rng(seed)
    if kind == "roof":
        g = photo("gravel")[..., 0]
        base = _tile_to(g[..., None], (size, size), rng, 0.5)[..., 0]
        lum = 0.35 + 0.12 * (base - base.mean()) / (base.std() + 1e-6) + 0.03 * smooth_noise(rng, (size, size), 3, True)
        rgb = np.clip(lum[..., None] * np.array([1.0, 0.97, 0.92], np.float32), 0, 1)
    else:
        rgb = wall_material(rng, (size, size), tpm, wrap=True)
    return np.concatenate([rgb, np.zeros((size, size, 1), np.float32)], axis=2)


def _window_content(rng: np.random.Generator, h: int, w: int, lit: bool):
    """Glass of one window: sky reflection, interior (a photo crop), curtains or blinds.
    Returns (rgb `[h x w x 3]`, emission `[h x w]`)."""
    yy = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    sky = np.array([0.42, 0.50, 0.58], np.float32) * (1.1 - 0.5 * yy)
    interior = photo_crop(rng, str(rng.choice(all_colour_photos())), (h, w), (0.15, 0.5))
    interior = ndimage.gaussian_filter(interior, (0.8, 0.8, 0))
    mix = rng.uniform(0.35, 0.7)
    # interior seen through the glass, plus a faint blurred reflection of the street
    rgb = (1 - mix) * sky + mix * 0.8 * interior + 0.06 * smooth_noise(rng, (h, w), 2.0)[..., None]
    # diagonal reflection streak, at a random position per window
    xx = np.linspace(0, 1, w, dtype=np.float32)[None, :, None]
    phase = rng.uniform(-0.5, 1.0)
    rgb = rgb + 0.12 * np.exp(-(((xx + 0.6 * yy) - phase) ** 2) / 0.01)
    cover = np.zeros((h, w), bool)
    style = rng.choice(["none", "curtain", "blind", "sides"], p=[0.3, 0.3, 0.2, 0.2])
    fabric_col = WALL_PALETTE[rng.integers(len(WALL_PALETTE))] * rng.uniform(0.7, 1.1)
    if style in ("curtain", "sides"):
        folds = 0.8 + 0.2 * np.sin(np.linspace(0, rng.uniform(8, 20), w) + rng.uniform(0, 6))[None, :]
        fab = folds[..., None] * fabric_col * (1 + 0.05 * smooth_noise(rng, (h, w), 0.7))[..., None]
        if style == "curtain":
            cover[: int(h * rng.uniform(0.2, 0.9))] = True
        else:
            k = int(w * rng.uniform(0.15, 0.35))
            cover[:, :k] = True
            cover[:, w - k :] = True
        rgb = np.where(cover[..., None], fab, rgb)
    elif style == "blind":
        n = int(h * rng.uniform(0.3, 1.0))
        period = max(2, int(rng.integers(3, 6)))
        slat = 0.75 + 0.25 * ((np.arange(n) % period) / period)[:, None, None]
        rgb[:n] = slat * fabric_col
        cover[:n] = True
    emission = np.zeros((h, w), np.float32)
    if lit:
        lum = rgb.mean(axis=2)
        emission = np.clip(rng.uniform(0.5, 1.0) * (0.45 + 0.8 * lum) * np.where(cover, 0.8, 1.0), 0, 1)
    return np.clip(rgb, 0, 1), emission


def _box(img, y0, y1, x0, x1, value):
    y0, y1, x0, x1 = (max(0, int(round(a))) for a in (y0, y1, x0, x1))
    img[y0:y1, x0:x1] = value


def make_facade(seed: int, width_m: float, height_m: float, tpm: float, landmark: str | None = None) -> np.ndarray:
    """One facade design, `[round(h*tpm) x round(w*tpm) x 4]` float32: RGB albedo + emission.

    Floors of 3 m; a ground floor with shop windows and a sign (text from skimage's `text`/`page`)
    or doors; upper floors with a window grid whose every window differs; string courses, a
    cornice, optional shutters and balconies. `landmark`: the name of a bundled colour photo
    painted as a mural over the upper floors, which makes the facade unique.
    """
    rng = np.random.default_rng(seed)
    H, W = int(round(height_m * tpm)), int(round(width_m * tpm))
    rgb = wall_material(rng, (H, W), tpm)
    emis = np.zeros((H, W), np.float32)
    floor_h = 3.0 * tpm
    n_floors = max(1, int(round(height_m / 3.0)))
    trim = WALL_PALETTE[rng.integers(len(WALL_PALETTE))] * rng.uniform(0.6, 1.1)
    frame = np.array([0.92, 0.92, 0.9], np.float32) * rng.uniform(0.2, 1.0)
    spacing = rng.uniform(2.0, 3.4) * tpm
    n_cols = max(1, int(W // spacing))
    margin = (W - n_cols * spacing) / 2
    win_w = rng.uniform(0.9, min(1.7, spacing / tpm - 0.5)) * tpm
    win_h = rng.uniform(1.3, 1.9) * tpm
    shutters = rng.random() < 0.3
    shutter_col = np.array(rng.choice([[0.2, 0.35, 0.25], [0.5, 0.2, 0.15], [0.25, 0.3, 0.45], [0.8, 0.78, 0.7]]), np.float32)
    balcony_floors = set(rng.choice(np.arange(1, n_floors), size=rng.integers(0, max(1, n_floors // 2)), replace=False).tolist()) if n_floors > 1 else set()
    lit_rate = rng.uniform(0.2, 0.6)

    mural_rows = (0, 0)
    if landmark is not None:
        # A mural over the upper floors, leaving the ground floor and top floor with windows.
        top = int(floor_h * 0.5)
        bot = H - int(floor_h * 1.1)
        mural_rows = (top, bot)
        mural = photo_crop(rng, landmark, (bot - top, W - int(0.6 * tpm)), (0.85, 1.0))
        x0 = int(0.3 * tpm)
        rgb[top:bot, x0 : x0 + mural.shape[1]] = 0.85 * mural + 0.15 * rgb[top:bot, x0 : x0 + mural.shape[1]]
        _box(rgb, top - 0.12 * tpm, top, x0, x0 + mural.shape[1], trim)
        _box(rgb, bot, bot + 0.12 * tpm, x0, x0 + mural.shape[1], trim)

    for f in range(n_floors):
        y_floor_bot = H - f * floor_h
        y_floor_top = y_floor_bot - floor_h
        # string course between floors (lighter band, shadow below)
        if f > 0:
            _box(rgb, y_floor_bot - 0.18 * tpm, y_floor_bot, 0, W, trim)
            _box(rgb, y_floor_bot, y_floor_bot + 0.05 * tpm, 0, W, rgb[min(H - 1, int(y_floor_bot) + 3), :] * 0.7)
        if f == 0:
            _ground_floor(rng, rgb, emis, y_floor_top, y_floor_bot, W, tpm, trim, frame, lit_rate)
            continue
        if landmark is not None and y_floor_bot > mural_rows[0] and y_floor_top < mural_rows[1]:
            continue
        wy0 = y_floor_top + 0.45 * tpm + (floor_h - 0.45 * tpm - win_h) * 0.35
        for c in range(n_cols):
            cx = margin + (c + 0.5) * spacing
            wx0, wx1 = cx - win_w / 2, cx + win_w / 2
            fr = 0.07 * tpm
            _box(rgb, wy0 - fr, wy0 + win_h + fr, wx0 - fr, wx1 + fr, frame)
            glass, e = _window_content(rng, int(round(win_h)), int(round(win_w)), rng.random() < lit_rate)
            y0i, x0i = int(round(wy0)), int(round(wx0))
            hh, ww = glass.shape[:2]
            hh, ww = min(hh, H - y0i), min(ww, W - x0i)
            rgb[y0i : y0i + hh, x0i : x0i + ww] = glass[:hh, :ww]
            emis[y0i : y0i + hh, x0i : x0i + ww] = e[:hh, :ww]
            # mullions
            _box(rgb, wy0, wy0 + win_h, cx - 0.03 * tpm, cx + 0.03 * tpm, frame)
            if rng.random() < 0.5:
                ym = wy0 + win_h * 0.35
                _box(rgb, ym - 0.03 * tpm, ym + 0.03 * tpm, wx0, wx1, frame)
            # sill with a shadow
            _box(rgb, wy0 + win_h + fr, wy0 + win_h + fr + 0.08 * tpm, wx0 - 0.12 * tpm, wx1 + 0.12 * tpm, trim * 1.1)
            _box(rgb, wy0 + win_h + fr + 0.08 * tpm, wy0 + win_h + fr + 0.14 * tpm, wx0 - 0.1 * tpm, wx1 + 0.1 * tpm, trim * 0.55)
            if shutters:
                sw = win_w * 0.45
                for sx0 in (wx0 - fr - sw, wx1 + fr):
                    slats = 0.8 + 0.2 * ((np.arange(int(round(win_h))) % 4) / 4.0)
                    y0s, x0s = int(round(wy0)), int(round(sx0))
                    if x0s < 0 or x0s + int(sw) > W:
                        continue
                    rgb[y0s : y0s + len(slats), x0s : x0s + int(sw)] = slats[:, None, None] * shutter_col
            if f in balcony_floors:
                by = y_floor_bot - 0.18 * tpm
                _box(rgb, by - 0.95 * tpm, by - 0.88 * tpm, wx0 - 0.3 * tpm, wx1 + 0.3 * tpm, frame * 0.5)
                xs = np.arange(int(max(0, wx0 - 0.3 * tpm)), int(min(W, wx1 + 0.3 * tpm)))
                bars = xs[(xs % max(3, int(0.12 * tpm))) < 2]
                rgb[int(by - 0.9 * tpm) : int(by), bars] = frame * 0.45
                _box(rgb, by - 0.05 * tpm, by + 0.1 * tpm, wx0 - 0.35 * tpm, wx1 + 0.35 * tpm, trim * 0.8)
    # cornice with dentils, and a dark shadow line under it
    ch = rng.uniform(0.35, 0.7) * tpm
    _box(rgb, 0, ch, 0, W, trim * 0.9)
    dent = int(max(3, 0.15 * tpm))
    xs = np.arange(W)
    rgb[int(ch) : int(ch + 0.12 * tpm), xs[(xs % (2 * dent)) < dent]] = trim * 0.75
    _box(rgb, ch + 0.12 * tpm, ch + 0.2 * tpm, 0, W, trim * 0.4)
    # drainpipe at a random side
    px = int(rng.choice([0.15 * tpm, W - 0.25 * tpm]))
    rgb[:, px : px + max(2, int(0.08 * tpm))] = np.array([0.35, 0.36, 0.37], np.float32) * rng.uniform(0.8, 1.2)
    # grain everywhere (breaks exact repetition of frames, sills, dentils at pixel scale)
    grain = 1.0 + 0.035 * smooth_noise(rng, (H, W), 0.6)[..., None] + 0.03 * smooth_noise(rng, (H, W), 0.06 * tpm)[..., None]
    rgb = np.clip(rgb * grain, 0, 1)
    return np.concatenate([rgb, emis[..., None]], axis=2).astype(np.float32)


def _ground_floor(rng, rgb, emis, y_top, y_bot, W, tpm, trim, frame, lit_rate):
    """Shop front (display windows with posters, a sign band with text) or doors and windows."""
    if rng.random() < 0.6:
        sign_h = 0.55 * tpm
        sign_col = np.array(rng.uniform(0.1, 0.9, 3), np.float32)
        sy0 = y_top + 0.15 * tpm
        _box(rgb, sy0, sy0 + sign_h, 0.2 * tpm, W - 0.2 * tpm, sign_col)
        y0s, y1s = int(sy0), int(sy0 + sign_h)
        rgb[y0s:y1s] *= 1.0 + 0.08 * smooth_noise(rng, (y1s - y0s, W), 1.5)[..., None]
        txt = photo_crop(rng, str(rng.choice(["text", "page"])), (int(sign_h * 0.8), int(min(W - 0.6 * tpm, rng.uniform(2.5, 6) * tpm))), (0.5, 1.0))
        ink = txt[..., :1] < 0.5
        ty, tx = int(sy0 + sign_h * 0.1), int(rng.uniform(0.3 * tpm, max(0.31 * tpm, W - txt.shape[1] - 0.3 * tpm)))
        region = rgb[ty : ty + txt.shape[0], tx : tx + txt.shape[1]]
        ink = ink[: region.shape[0], : region.shape[1]]
        ink_col = 1.0 - sign_col if rng.random() < 0.7 else np.full(3, 0.05, np.float32)
        region[:] = np.where(ink, ink_col, region)
        emis[ty : ty + region.shape[0], tx : tx + region.shape[1]] = np.where(ink[..., 0], 0.9, 0.0)
        wy0, wy1 = sy0 + sign_h + 0.25 * tpm, y_bot - 0.45 * tpm
        n = max(1, int(W // (rng.uniform(2.5, 4.5) * tpm)))
        seg = W / n
        for i in range(n):
            x0, x1 = i * seg + 0.25 * tpm, (i + 1) * seg - 0.25 * tpm
            _box(rgb, wy0 - 0.08 * tpm, wy1 + 0.08 * tpm, x0 - 0.08 * tpm, x1 + 0.08 * tpm, frame * 0.6)
            glass, e = _window_content(rng, int(round(wy1 - wy0)), int(round(x1 - x0)), rng.random() < 0.8)
            if rng.random() < 0.7:  # poster in the display window
                ph, pw = int(glass.shape[0] * rng.uniform(0.4, 0.75)), int(glass.shape[1] * rng.uniform(0.3, 0.6))
                poster = photo_crop(rng, str(rng.choice(all_colour_photos())), (ph, pw), (0.5, 1.0))
                py, px = int(rng.integers(0, glass.shape[0] - ph + 1)), int(rng.integers(0, glass.shape[1] - pw + 1))
                glass[py : py + ph, px : px + pw] = poster
            y0i, x0i = int(round(wy0)), int(round(x0))
            hh, ww = min(glass.shape[0], rgb.shape[0] - y0i), min(glass.shape[1], W - x0i)
            rgb[y0i : y0i + hh, x0i : x0i + ww] = glass[:hh, :ww]
            emis[y0i : y0i + hh, x0i : x0i + ww] = e[:hh, :ww]
            if i == n // 2:  # the shop door, in front of this display window
                door = np.array([0.25, 0.18, 0.12], np.float32) * rng.uniform(0.6, 1.6)
                dx0 = (x0 + x1) / 2 - 0.55 * tpm
                _box(rgb, wy0 - 0.08 * tpm, y_bot, dx0 - 0.08 * tpm, dx0 + 1.18 * tpm, frame * 0.6)
                _box(rgb, wy0, y_bot, dx0, dx0 + 1.1 * tpm, door)
                _box(rgb, wy0 + 0.2 * tpm, wy0 + 1.1 * tpm, dx0 + 0.2 * tpm, dx0 + 0.9 * tpm, door * 1.6)
                _box(emis, wy0 - 0.08 * tpm, y_bot, dx0 - 0.08 * tpm, dx0 + 1.18 * tpm, 0.0)
    else:
        n = max(1, int(W // (rng.uniform(2.5, 3.5) * tpm)))
        seg = W / n
        door_i = int(rng.integers(n))
        for i in range(n):
            cx = (i + 0.5) * seg
            if i == door_i:
                door = np.array([0.3, 0.2, 0.12], np.float32) * rng.uniform(0.5, 1.8)
                _box(rgb, y_bot - 2.3 * tpm, y_bot, cx - 0.6 * tpm, cx + 0.6 * tpm, trim * 0.7)
                _box(rgb, y_bot - 2.2 * tpm, y_bot, cx - 0.5 * tpm, cx + 0.5 * tpm, door)
                for k in range(3):  # panels
                    py = y_bot - 2.1 * tpm + k * 0.7 * tpm
                    _box(rgb, py, py + 0.55 * tpm, cx - 0.4 * tpm, cx - 0.05 * tpm, door * 1.3)
                    _box(rgb, py, py + 0.55 * tpm, cx + 0.05 * tpm, cx + 0.4 * tpm, door * 1.3)
                _box(rgb, y_bot - 0.15 * tpm, y_bot, cx - 0.9 * tpm, cx + 0.9 * tpm, np.full(3, 0.55, np.float32))
            else:
                ww, wh = 1.1 * tpm, 1.5 * tpm
                wy0 = y_bot - 2.4 * tpm
                _box(rgb, wy0 - 0.07 * tpm, wy0 + wh + 0.07 * tpm, cx - ww / 2 - 0.07 * tpm, cx + ww / 2 + 0.07 * tpm, frame)
                glass, e = _window_content(rng, int(round(wh)), int(round(ww)), rng.random() < lit_rate)
                y0i, x0i = int(round(wy0)), int(round(cx - ww / 2))
                rgb[y0i : y0i + glass.shape[0], x0i : x0i + glass.shape[1]] = glass
                emis[y0i : y0i + glass.shape[0], x0i : x0i + glass.shape[1]] = e
    # plinth
    _box(rgb, y_bot - 0.35 * tpm, y_bot, 0, W, trim * 0.6)


# ----------------------------------------------------------------------------------------------
# Anti-aliased procedural patterns evaluated per pixel (ground, sky)


class ValueNoise:
    """2D value noise on an integer lattice with smooth interpolation; `fbm` fades out octaves finer
    than the pixel footprint so the ground never aliases."""

    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        self.perm = rng.permutation(256).astype(np.int64)
        self.values = rng.uniform(-1, 1, 256).astype(np.float32)
        # the lattice value of cell (a, b), values[perm[(perm[a] + b) & 255]], as one table
        # (flat, index a * 256 + b): one gather per corner instead of three
        p = self.perm
        self.lattice = self.values[p[(p[:, None] + np.arange(256)[None, :]) & 255]].ravel()

    def noise(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        xi, yi = np.floor(x), np.floor(y)
        fx, fy = (x - xi).astype(np.float32), (y - yi).astype(np.float32)
        xi, yi = xi.astype(np.int64) & 255, yi.astype(np.int64) & 255
        row0, row1 = xi << 8, ((xi + 1) & 255) << 8
        y1 = (yi + 1) & 255
        h = self.lattice
        sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        top = h[row0 + yi] * (1 - sx) + h[row1 + yi] * sx
        bot = h[row0 + y1] * (1 - sx) + h[row1 + y1] * sx
        return top * (1 - sy) + bot * sy

    def fbm(self, x, y, footprint, base_freq: float, octaves: int, gain: float = 0.6) -> np.ndarray:
        """Sum of octaves at frequencies base_freq * 2^k (cycles per metre); each octave fades to
        zero as its period approaches two pixel footprints (`footprint` in metres, `[N]`)."""
        out = np.zeros(np.shape(x), np.float32)
        amp, freq = 1.0, base_freq
        live = None  # indices of the points where this octave still shows (None: all)
        for k in range(octaves):
            fp = footprint if live is None else footprint[live]
            fade = np.clip(2.0 - 4.0 * fp * freq, 0.0, 1.0).astype(np.float32)
            keep = fade > 0
            if not keep.all():  # finer octaves fade out first: evaluate only where they show
                live = np.flatnonzero(keep) if live is None else live[keep]
                fade = fade[keep]
                if len(live) == 0:
                    break
            xl, yl = (x, y) if live is None else (x[live], y[live])
            # rotate/offset each octave so lattices don't line up
            c, s = np.cos(1.1 * k), np.sin(1.1 * k)
            octave = amp * fade * self.noise((c * xl - s * yl) * freq + 17.3 * k, (s * xl + c * yl) * freq - 9.1 * k)
            if live is None:
                out += octave
            else:
                out[live] += octave
            amp *= gain
            freq *= 2.0
        return out


def box_filtered_stripes(x: np.ndarray, footprint: np.ndarray, period: float, width: float, offset: float = 0.0) -> np.ndarray:
    """Coverage in [0, 1] of stripes [k*period + offset, k*period + offset + width) over the
    interval x +- footprint/2: the exact box filter of the pattern, so no moiré at any distance."""

    def F(t):
        t = t - offset
        return np.floor(t / period) * width + np.minimum(np.mod(t, period), width)

    fp = np.maximum(footprint, 1e-6)
    return ((F(x + fp / 2) - F(x - fp / 2)) / fp).astype(np.float32)
