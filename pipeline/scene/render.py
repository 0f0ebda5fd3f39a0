"""Rendering of the city: exact ray casting of its axis-aligned quads and ground plane
(`raycast`), mip-mapped textures, daylight and night shading, and the image conditions of the
queries. Every stage is batched over pixels in numpy.

Cameras follow pycolmap: `cam_from_world` = (R, t) with x_cam = R x_world + t, the camera looks
along +z with x right and y down, PINHOLE intrinsics, and the centre of the top-left pixel is at
(0.5, 0.5). The ray of pixel (col i, row j) goes through ((i + 0.5 - cx) / fx, (j + 0.5 - cy) / fy, 1),
so the depth map (z in the camera frame) back-projects exactly onto pycolmap's projection.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ...core.errors import UnknownNameError
from .layout import ROOF, CityLayout
from .raycast import (
    GROUND,
    SKY,
    Intrinsics,
    QuadWindows,
    cast_image,
    cast_rays,
    quad_corners,
    silhouette_pixels,
    visible_quads,
)
from .textures import (
    MipTexture,
    ValueNoise,
    box_filtered_stripes,
    make_facade,
    make_material,
)

log = logging.getLogger(__name__)

MATERIAL_SIZE = 512

# colours of the sky and the lights (linear radiance)
HORIZON_DAY = np.array([0.80, 0.85, 0.90], np.float32)
ZENITH_DAY = np.array([0.36, 0.55, 0.86], np.float32)
HORIZON_NIGHT = np.array([0.07, 0.065, 0.07], np.float32)
ZENITH_NIGHT = np.array([0.01, 0.015, 0.03], np.float32)
SUN = np.array([1.0, 0.98, 0.93], np.float32)
AMBIENT_NIGHT = np.array([0.05, 0.055, 0.07], np.float32)
WINDOW_LIGHT = np.array([1.35, 1.05, 0.65], np.float32)


@dataclass(frozen=True)
class Condition:
    """How a query image is taken: exposure (gain), white balance (RGB gains; >1 red: warm),
    gamma, Gaussian blur (sigma, px), horizontal motion blur (length, px), sensor noise (sigma
    on the 0-255 scale) and night (dark scene, lit windows)."""

    name: str
    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    blur: float = 0.0
    motion: int = 0
    noise: float = 1.0
    night: bool = False


CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in [
        Condition("day"),
        Condition("overexposed", exposure=1.7, gamma=1.1),
        Condition("underexposed", exposure=0.45, noise=2.0),
        Condition("warm", exposure=0.85, white_balance=(1.18, 1.0, 0.74)),
        Condition("cool", white_balance=(0.8, 0.97, 1.25)),
        Condition("noise", noise=9.0),
        Condition("blur", blur=1.4, motion=5),
        Condition("night", exposure=1.6, noise=4.0, night=True),
    ]
}
DATABASE_CONDITION = Condition("database")


def get_condition(name: str) -> Condition:
    if name not in CONDITIONS:
        raise UnknownNameError("scene condition", name, CONDITIONS)
    return CONDITIONS[name]


class SceneAssets:
    """A layout with its textures built: what a render worker holds. Deterministic for a layout."""

    def __init__(self, layout: CityLayout, textures: list[MipTexture] | None = None):
        """`textures`: one per design, then one per material; None builds each on first use
        (a single view needs only the textures it sees)."""
        self.layout = layout
        self._textures = list(textures) if textures is not None else [None] * (len(layout.designs) + len(layout.material_seeds))
        self.noise = ValueNoise(layout.seed + 7)
        # per-quad light: sky ambient + sun on the quad's normal (no cast shadows)
        n = np.zeros((layout.num_quads, 3))
        n[np.arange(layout.num_quads), layout.axis] = layout.sign
        self.quad_light = (0.65 + 0.5 * np.clip(n @ layout.sun_dir, 0, None)).astype(np.float32)
        self.ground_light = np.float32(0.65 + 0.5 * max(0.0, layout.sun_dir[2]))
        self.corners = quad_corners(layout)  # [Q x 4 x 3], for culling
        # texels per metre along each quad's texture axes, signed (u right, v down)
        self.u_scale = layout.u_sign * layout.texels_per_m
        self.v_scale = layout.v_sign * layout.texels_per_m

    def texture(self, i: int) -> MipTexture:
        if self._textures[i] is None:
            self._textures[i] = build_texture(self.layout, i)
        return self._textures[i]

    def visible_quads(self, intr: Intrinsics, R, t, far: float) -> QuadWindows:
        return visible_quads(self.layout, self.corners, intr, R, t, far)


def build_texture(layout: CityLayout, i: int) -> MipTexture:
    """Texture `i` of a layout: designs first (clamped), then tileable materials (the last is
    the roof). Deterministic: seeded by the layout."""
    tpm = layout.texels_per_m
    if i < len(layout.designs):
        d = layout.designs[i]
        return MipTexture.build(make_facade(d.seed, d.width, d.height, tpm, d.landmark), wrap=False)
    k = i - len(layout.designs)
    kind = "roof" if k == len(layout.material_seeds) - 1 else "wall"
    return MipTexture.build(make_material(layout.material_seeds[k], kind, MATERIAL_SIZE, tpm), wrap=True)


def render_geometry(assets: SceneAssets, intr: Intrinsics, R: np.ndarray, t: np.ndarray, far: float,
                    windows: QuadWindows | None = None):
    """Ray-cast one view. Returns (depth `[H x W]` float64, z in the camera frame, inf for sky;
    surface `[H x W]` int64: quad id, GROUND or SKY; ray directions `[3 x H x W]`)."""
    if windows is None:
        windows = assets.visible_quads(intr, R, t, far)
    return cast_image(assets.layout, intr, R, t, far, windows)


# Shading works on structure-of-arrays: ray directions, colours and albedos are `[3 x N]`, so
# every numpy operation runs over N contiguous values (an `[N x 3]` array broadcast against an
# `[N]` one runs numpy's inner loop three values at a time, several times slower).


def antialias_edges(assets: SceneAssets, intr: Intrinsics, R, t, surf, day, night, far,
                    windows: QuadWindows) -> None:
    """Replace the colour of pixels on silhouettes (surface changes to a 4-neighbour) by the mean of
    4 rotated-grid sub-samples, in place (`day`, `night`: `[3 x H x W]`; night may be None), so
    building outlines are not jagged. Depth stays the pixel centre's."""
    ys, xs = silhouette_pixels(surf)
    if len(ys) == 0:
        return
    offsets = np.array([[-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]])
    u = (xs[None, :] + 0.5 + offsets[:, :1] - intr.cx) / intr.fx
    v = (ys[None, :] + 0.5 + offsets[:, 1:] - intr.cy) / intr.fy
    d = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ R  # [4E x 3], sample-major
    C = -R.T @ t
    s, q = cast_rays(assets.layout, C, d, xs, ys, far, windows)
    dsub, nsub = shade_rays(assets, intr, R, t, s, q, np.ascontiguousarray(d.T), far, night is not None)
    day[:, ys, xs] = dsub.reshape(3, 4, -1).mean(axis=1)
    if night is not None:
        night[:, ys, xs] = nsub.reshape(3, 4, -1).mean(axis=1)


def _ground_albedo(assets: SceneAssets, x, y, fp):
    """Asphalt roads with dashed centre lines, paved sidewalks with curbs, grass outside the city:
    `[3 x N]`. Every pattern is box-filtered or octave-faded by the footprint `fp` (metres), and
    evaluated only on the pixels that show it."""
    L = assets.layout
    P, S, sw = L.period, L.street_width, L.sidewalk_width
    ex, ey = L.extent
    mx, my = np.mod(x, P), np.mod(y, P)
    inside = (x >= 0) & (x <= ex) & (y >= 0) & (y <= ey)
    in_x = inside & (my < S)  # corridor of a street along x
    in_y = inside & (mx < S)
    road = (in_x & (my >= sw) & (my < S - sw)) | (in_y & (mx >= sw) & (mx < S - sw))
    walk = (in_x | in_y) & ~road
    grass = ~inside
    nz = assets.noise
    grain = nz.fbm(x, y, fp, 0.4, 9)
    out = np.empty((3, len(x)), np.float32)
    # asphalt (also under the blocks, which buildings hide), with dashed centre lines on the roads
    lum = 0.30 + 0.05 * grain
    for along, across, in_a, in_b in ((x, my, in_x, in_y), (y, mx, in_y, in_x)):
        i = np.flatnonzero(road & in_a & ~in_b)
        dash = (box_filtered_stripes(along[i], fp[i], 6.0, 3.0)
                * box_filtered_stripes(across[i], fp[i], P, 0.14, S / 2 - 0.07))
        lum[i] = lum[i] * (1 - dash) + 0.85 * dash
    out[:] = lum[None, :] * np.array([1.0, 1.0, 1.02], np.float32)[:, None]
    # sidewalk: slabs of 0.6 m with joints, per-slab shade faded out once slabs are sub-pixel
    i = np.flatnonzero(walk)
    if len(i):
        xw, yw, fw = x[i], y[i], fp[i]
        joints = np.maximum(box_filtered_stripes(xw, fw, 0.6, 0.02), box_filtered_stripes(yw, fw, 0.6, 0.02))
        slab = nz.values[(np.floor(xw / 0.6).astype(np.int64) * 73 + np.floor(yw / 0.6).astype(np.int64) * 151) & 255]
        slab_fade = np.clip(1.5 - fw / 0.3, 0, 1)
        wl = (0.58 + 0.04 * slab * slab_fade + 0.05 * grain[i]) * (1 - 0.35 * joints)
        curb = np.zeros(len(i), np.float32)
        for m, c in ((my[i], in_x[i]), (mx[i], in_y[i])):
            near_edge = box_filtered_stripes(m, fw, P, 0.2, sw - 0.2) + box_filtered_stripes(m, fw, P, 0.2, S - sw)
            curb = np.maximum(curb, near_edge * c)
        wl = wl * (1 - curb) + 0.75 * curb
        out[:, i] = wl[None, :] * np.array([1.0, 0.98, 0.95], np.float32)[:, None]
    # open land outside the city
    i = np.flatnonzero(grass)
    if len(i):
        gl = 0.5 + 0.25 * grain[i] + 0.2 * nz.fbm(x[i] * 0.05, y[i] * 0.05, fp[i] * 0.05, 1.0, 3)
        out[:, i] = gl[None, :] * np.array([0.38, 0.5, 0.25], np.float32)[:, None]
    return out


def _sky(assets: SceneAssets, C, d, far):
    """Day and night sky colours `[3 x N]` for world rays `[3 x N]`: gradient + clouds on a
    plane at 800 m."""
    n = d / np.linalg.norm(d, axis=0)
    el = np.clip(n[2], 0, 1)
    day = HORIZON_DAY[:, None] + (ZENITH_DAY - HORIZON_DAY)[:, None] * np.sqrt(el)
    up = np.flatnonzero(n[2] > 0.02)
    if len(up):
        s = (800.0 - C[2]) / n[2, up]
        px, py = C[0] + s * n[0, up], C[1] + s * n[1, up]
        fp = s * 0.004
        cl = np.clip(assets.noise.fbm(px, py, fp, 1 / 400.0, 6) * 1.2 + 0.1, 0, 1)
        day[:, up] = day[:, up] * (1 - 0.8 * cl) + 0.95 * 0.8 * cl
    night = HORIZON_NIGHT[:, None] + (ZENITH_NIGHT - 0.07)[:, None] * np.sqrt(el)
    return day.astype(np.float32), night.astype(np.float32)


def _ground_surface(assets: SceneAssets, C, s, q, d, du, dv):
    """Albedo `[3 x N]`, light `[N]` and night emission `[N]` (None: dark) of rays `d`
    `[3 x N]` that hit the ground at ray parameter `s`."""
    x, y = C[0] + s * d[0], C[1] + s * d[1]
    # world derivatives of the hit point per pixel step: dX/du = s (d_u - d (n.d_u)/(n.d)), n = z
    Xu = s * (du[:, None] - d * (du[2] / d[2]))
    Xv = s * (dv[:, None] - d * (dv[2] / d[2]))
    fp = np.maximum(np.linalg.norm(Xu, axis=0), np.linalg.norm(Xv, axis=0))
    albedo = _ground_albedo(assets, x, y, fp)
    return albedo, np.full(len(s), assets.ground_light, np.float32), None


def _wall_surface(assets: SceneAssets, C, s, q, d, du, dv):
    """Albedo `[3 x N]`, light `[N]` and night emission `[N]` of rays `d` `[3 x N]` that hit
    quads `q`: their textures, trilinearly filtered by the pixel footprint in texels."""
    L = assets.layout
    k = np.arange(len(q))
    a, ua, va = L.axis[q], L.u_axis[q], L.v_axis[q]
    d_n, d_u, d_v = d[a, k], d[ua, k], d[va, k]  # along the normal and the texture axes
    # world derivatives of the hit point per pixel step along the texture axes:
    # dX/du = s (d_u - d (n.d_u)/(n.d))
    ru, rv = du[a] / d_n, dv[a] / d_n
    Xu_u, Xu_v = s * (du[ua] - d_u * ru), s * (du[va] - d_v * ru)
    Xv_u, Xv_v = s * (dv[ua] - d_u * rv), s * (dv[va] - d_v * rv)
    us, vs = assets.u_scale[q], assets.v_scale[q]
    U = us * ((C[ua] + s * d_u) - L.u_ref[q]) + L.tex_origin[q, 0]
    V = vs * ((C[va] + s * d_v) - L.v_ref[q]) + L.tex_origin[q, 1]
    fpt = np.maximum(np.hypot(us * Xu_u, vs * Xu_v), np.hypot(us * Xv_u, vs * Xv_v))
    lod = np.log2(np.maximum(fpt, 1e-6))
    rgba = _sample_textures(assets, L.texture[q], U, V, lod)
    # contact shadow at the foot of walls (no cast shadows otherwise)
    zf = C[2] + s * d[2]
    occl = np.where(L.kind[q] == ROOF, 1.0, 1.0 - 0.3 * np.exp(-zf / 0.6))
    light = (assets.quad_light[q] * occl).astype(np.float32)
    return rgba[:3], light, rgba[3]


def _sample_textures(assets: SceneAssets, tex, U, V, lod) -> np.ndarray:
    """`[4 x N]` float32 lookups of texture `tex[i]` at (U, V, lod)[i]: the rays are sorted by
    texture once, then each texture samples its run."""
    order = np.argsort(tex, kind="stable")
    ts = tex[order]
    starts = np.flatnonzero(np.r_[len(ts) > 0, ts[1:] != ts[:-1]])
    ends = np.r_[starts[1:], len(ts)]
    out = np.empty((4, len(tex)), np.float32)
    for a, b in zip(starts.tolist(), ends.tolist()):
        i = order[a:b]
        out[:, i] = assets.texture(int(ts[a])).sample(U[i], V[i], lod[i])
    return out


def shade(assets: SceneAssets, intr: Intrinsics, R, t, depth, surf, d, far, night: bool = True):
    """Day and night radiance images `[3 x H x W]` float32 of a ray-cast view (`d`: its ray
    directions `[3 x H x W]`); night is None unless asked for."""
    H, W = depth.shape
    day, nite = shade_rays(assets, intr, R, t, depth.reshape(-1), surf.reshape(-1), d.reshape(3, -1), far, night)
    return day.reshape(3, H, W), (nite.reshape(3, H, W) if night else None)


def shade_rays(assets: SceneAssets, intr: Intrinsics, R, t, s_all, q_all, d_all, far, night: bool = True):
    """Day and night radiance `[3 x N]` of rays `d_all` `[3 x N]` that hit surfaces `q_all` `[N]`
    at z-depth `s_all` `[N]`; texture filtering uses the footprint of one pixel. Night is None
    unless asked for."""
    C = -R.T @ t
    du, dv = R[0] / intr.fx, R[1] / intr.fy  # world change of the ray per pixel step in u / v
    day = np.empty((3, len(s_all)), np.float32)
    nite = np.empty((3, len(s_all)), np.float32) if night else None
    sky = np.flatnonzero(q_all == SKY)
    if len(sky):
        sky_day, sky_night = _sky(assets, C, d_all[:, sky], far)
        day[:, sky] = sky_day
        if night:
            nite[:, sky] = sky_night
    for surface, idx in ((_ground_surface, np.flatnonzero(q_all == GROUND)),
                         (_wall_surface, np.flatnonzero(q_all >= 0))):
        if len(idx) == 0:
            continue
        s, d = s_all[idx], d_all[:, idx]
        albedo, light, emis = surface(assets, C, s, q_all[idx], d, du, dv)
        fog = (1.0 - np.exp(-3.0 * (s * np.linalg.norm(d, axis=0)) / far)).astype(np.float32)
        day[:, idx] = albedo * (light * SUN[:, None]) * (1 - fog) + HORIZON_DAY[:, None] * fog
        if night:
            lit = albedo * AMBIENT_NIGHT[:, None]
            if emis is not None:
                lit = lit + emis * WINDOW_LIGHT[:, None] * (0.35 + 0.65 * albedo)
            nite[:, idx] = lit * (1 - fog) + HORIZON_NIGHT[:, None] * fog
    return day, nite


def apply_condition(day: np.ndarray, night: np.ndarray | None, cond: Condition, rng: np.random.Generator) -> np.ndarray:
    """Photograph a radiance image `[H x W x 3]` under `cond`: `[H x W x 3]` uint8."""
    img = night if cond.night else day
    gain = cond.exposure * np.asarray(cond.white_balance, np.float32)
    if np.any(gain != 1):  # (multiplying by 1 changes nothing: the database images skip it)
        img = img * gain
    if cond.blur > 0:
        img = ndimage.gaussian_filter(img, (cond.blur, cond.blur, 0), mode="nearest")
    if cond.motion > 1:
        img = ndimage.uniform_filter1d(img, cond.motion, axis=1, mode="nearest")
    img = np.clip(img, 0, 1)
    if cond.gamma != 1:
        img = img ** (1.0 / cond.gamma)
    img = img * 255.0
    if cond.noise > 0:
        img = img + rng.normal(0.0, cond.noise, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def render_view(assets: SceneAssets, intr: Intrinsics, R: np.ndarray, t: np.ndarray,
                conditions: list[Condition], seed: int, far: float):
    """Render one pose under several conditions (geometry and textures are shared).
    Returns (depth `[H x W]` float32 z-depth, 0 where nothing within `far`; {name: uint8 image})."""
    windows = assets.visible_quads(intr, R, t, far)
    depth, surf, d = render_geometry(assets, intr, R, t, far, windows)
    night = any(c.night for c in conditions)
    day, nite = shade(assets, intr, R, t, depth, surf, d, far, night)
    antialias_edges(assets, intr, R, t, surf, day, nite, far, windows)
    # [3 x H x W] -> [H x W x 3], the layout images are photographed in
    day = np.ascontiguousarray(np.moveaxis(day, 0, -1))
    nite = np.ascontiguousarray(np.moveaxis(nite, 0, -1)) if night else None
    images = {}
    for i, c in enumerate(conditions):
        images[c.name] = apply_condition(day, nite, c, np.random.default_rng([seed, i]))
    depth32 = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return depth32, images
