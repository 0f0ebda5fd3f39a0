"""Exact ray casting of the city (axis-aligned quads + ground plane) in numpy, with mip-mapped
textures, daylight and night shading, and the image conditions of the queries.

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
from .textures import (
    MipTexture,
    ValueNoise,
    box_filtered_stripes,
    make_facade,
    make_material,
)

log = logging.getLogger(__name__)

SKY, GROUND = -2, -1
NEAR = 0.05
MATERIAL_SIZE = 512


@dataclass(frozen=True)
class Intrinsics:
    """PINHOLE camera: image size in pixels and fx, fy, cx, cy (COLMAP conventions)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> "Intrinsics":
        f = width / 2 / np.tan(np.radians(fov_deg) / 2)
        return cls(width, height, float(f), float(f), width / 2.0, height / 2.0)

    @property
    def params(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy]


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
        # quad corners for culling: [Q x 4 x 3], in cyclic order
        lo, hi = layout.lo, layout.hi
        corners = np.repeat(lo[:, None, :], 4, axis=1).copy()
        for q in range(layout.num_quads):
            a, b = [k for k in range(3) if k != layout.axis[q]]
            for c, (sa, sb) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
                corners[q, c, a] = hi[q, a] if sa else lo[q, a]
                corners[q, c, b] = hi[q, b] if sb else lo[q, b]
        self.corners = corners


    def texture(self, i: int) -> MipTexture:
        if self._textures[i] is None:
            self._textures[i] = build_texture(self.layout, i)
        return self._textures[i]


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


def pixel_rays(intr: Intrinsics, R: np.ndarray) -> np.ndarray:
    """World directions `[H x W x 3]` (camera z component 1) through the pixel centres."""
    u = (np.arange(intr.width) + 0.5 - intr.cx) / intr.fx
    v = (np.arange(intr.height) + 0.5 - intr.cy) / intr.fy
    d = np.empty((intr.height, intr.width, 3))
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d @ R  # R^T d for every pixel


def _visible_quads(assets: SceneAssets, intr: Intrinsics, R, t, C, far):
    """Quads that face the camera, lie within `far`, and whose clipped projection meets the image.
    Returns a list of (quad, x0, x1, y0, y1) pixel windows."""
    L = assets.layout
    facing = L.sign * (C[L.axis] - L.coord) > 1e-9
    nearest = np.clip(C, L.lo, L.hi)
    close = np.linalg.norm(nearest - C, axis=1) < far
    cand = np.flatnonzero(facing & close)
    if len(cand) == 0:
        return []
    pc = assets.corners[cand] @ R.T + t  # [K x 4 x 3]
    z = pc[..., 2]
    front = z > NEAR
    # near-plane clipping: the points where edges cross z = NEAR join the projected front corners
    pts = [np.where(front[..., None], pc, np.nan)]
    nxt = np.roll(pc, -1, axis=1)
    zn = nxt[..., 2]
    cross = front != (zn > NEAR)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (NEAR - z) / (zn - z)
        pts.append(np.where(cross[..., None], pc + s[..., None] * (nxt - pc), np.nan))
    P = np.concatenate(pts, axis=1)  # [K x 8 x 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        px = intr.fx * P[..., 0] / P[..., 2] + intr.cx
        py = intr.fy * P[..., 1] / P[..., 2] + intr.cy
    ok = front.any(axis=1)
    out = []
    for k in np.flatnonzero(ok):
        x0 = max(0, int(np.floor(np.nanmin(px[k]) - 0.5)) - 1)
        x1 = min(intr.width, int(np.ceil(np.nanmax(px[k]) - 0.5)) + 2)
        y0 = max(0, int(np.floor(np.nanmin(py[k]) - 0.5)) - 1)
        y1 = min(intr.height, int(np.ceil(np.nanmax(py[k]) - 0.5)) + 2)
        if x1 > x0 and y1 > y0:
            out.append((int(cand[k]), x0, x1, y0, y1))
    return out


def render_geometry(assets: SceneAssets, intr: Intrinsics, R: np.ndarray, t: np.ndarray, far: float):
    """Ray-cast one view. Returns (depth `[H x W]` float64, z in the camera frame, inf for sky;
    surface `[H x W]` int64: quad id, GROUND or SKY; rays `[H x W x 3]`)."""
    L = assets.layout
    C = -R.T @ t
    d = pixel_rays(intr, R)
    depth = np.full(d.shape[:2], np.inf)
    surf = np.full(d.shape[:2], SKY, np.int64)
    norm = np.linalg.norm(d, axis=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ground = np.where(d[..., 2] < 0, -C[2] / d[..., 2], np.inf)
    g = s_ground * norm < far
    depth[g], surf[g] = s_ground[g], GROUND
    eps = 1e-7
    for q, x0, x1, y0, y1 in _visible_quads(assets, intr, R, t, C, far):
        a = L.axis[q]
        D = d[y0:y1, x0:x1]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (L.coord[q] - C[a]) / D[..., a]
        hit = (s > 0) & (s < depth[y0:y1, x0:x1]) & (s * norm[y0:y1, x0:x1] < far)
        for b in range(3):
            if b != a:
                X = C[b] + s * D[..., b]
                hit &= (X >= L.lo[q, b] - eps) & (X <= L.hi[q, b] + eps)
        depth[y0:y1, x0:x1][hit] = s[hit]
        surf[y0:y1, x0:x1][hit] = q
    return depth, surf, d


def cast_rays(assets: SceneAssets, C: np.ndarray, d: np.ndarray, quads, far: float):
    """Ray-cast a list of rays `[N x 3]` from C against the ground and `quads` (ids).
    Returns (z-depth `[N]`, inf for sky; surface `[N]`)."""
    L = assets.layout
    norm = np.linalg.norm(d, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d[:, 2] < 0, -C[2] / d[:, 2], np.inf)
    q = np.where(s * norm < far, GROUND, SKY)
    s = np.where(q == GROUND, s, np.inf)
    eps = 1e-7
    for k in quads:
        a = L.axis[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            sk = (L.coord[k] - C[a]) / d[:, a]
        hit = (sk > 0) & (sk < s) & (sk * norm < far)
        for b in range(3):
            if b != a:
                X = C[b] + sk * d[:, b]
                hit &= (X >= L.lo[k, b] - eps) & (X <= L.hi[k, b] + eps)
        s[hit], q[hit] = sk[hit], k
    return s, q


def antialias_edges(assets: SceneAssets, intr: Intrinsics, R, t, surf, day, night, far, quads) -> None:
    """Replace the colour of pixels on silhouettes (surface changes to a 4-neighbour) by the mean of
    4 rotated-grid sub-samples, in place, so building outlines are not jagged. Depth stays the
    pixel centre's."""
    edge = np.zeros(surf.shape, bool)
    dx = surf[:, 1:] != surf[:, :-1]
    dy = surf[1:, :] != surf[:-1, :]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    ys, xs = np.nonzero(edge)
    if len(ys) == 0:
        return
    offsets = np.array([[-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]])
    u = (xs[None, :] + 0.5 + offsets[:, :1] - intr.cx) / intr.fx
    v = (ys[None, :] + 0.5 + offsets[:, 1:] - intr.cy) / intr.fy
    d = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ R
    C = -R.T @ t
    s, q = cast_rays(assets, C, d, quads, far)
    dsub, nsub = shade_rays(assets, intr, R, t, s, q, d, far)
    day[ys, xs] = dsub.reshape(4, -1, 3).mean(axis=0)
    night[ys, xs] = nsub.reshape(4, -1, 3).mean(axis=0)


def _footprint(s, d, du, dv, axis):
    """World-space derivatives of the hit point with respect to the pixel coordinates, on planes
    normal to `axis` (`[N]` per pixel): dX/du = s (d_u - d (n.d_u)/(n.d)). Returns two `[N x 3]`."""
    idx = np.arange(len(s))
    nd = d[idx, axis]
    Xu = s[:, None] * (du[None, :] - d * (du[axis] / nd)[:, None])
    Xv = s[:, None] * (dv[None, :] - d * (dv[axis] / nd)[:, None])
    return Xu, Xv


def _ground_albedo(assets: SceneAssets, x, y, fp):
    """Asphalt roads with dashed centre lines, paved sidewalks with curbs, grass outside the city.
    Every pattern is box-filtered or octave-faded by the footprint `fp` (metres)."""
    L = assets.layout
    P, S, sw = L.period, L.street_width, L.sidewalk_width
    ex, ey = L.extent
    mx, my = np.mod(x, P), np.mod(y, P)
    inside = (x >= 0) & (x <= ex) & (y >= 0) & (y <= ey)
    in_x = inside & (my < S)  # corridor of a street along x
    in_y = inside & (mx < S)
    road = (in_x & (my >= sw) & (my < S - sw)) | (in_y & (mx >= sw) & (mx < S - sw))
    walk = (in_x | in_y) & ~road
    nz = assets.noise
    grain = nz.fbm(x, y, fp, 0.4, 9)
    out = np.empty((len(x), 3), np.float32)
    # asphalt
    lum = 0.30 + 0.05 * grain
    dash = box_filtered_stripes(x, fp, 6.0, 3.0) * box_filtered_stripes(my, fp, P, 0.14, S / 2 - 0.07) * in_x * ~in_y
    dash += box_filtered_stripes(y, fp, 6.0, 3.0) * box_filtered_stripes(mx, fp, P, 0.14, S / 2 - 0.07) * in_y * ~in_x
    lum = lum * (1 - dash) + 0.85 * dash
    out[:] = lum[:, None] * np.array([1.0, 1.0, 1.02], np.float32)
    # sidewalk: slabs of 0.6 m with joints, per-slab shade faded out once slabs are sub-pixel
    joints = np.maximum(box_filtered_stripes(x, fp, 0.6, 0.02), box_filtered_stripes(y, fp, 0.6, 0.02))
    slab = nz.values[(np.floor(x / 0.6).astype(np.int64) * 73 + np.floor(y / 0.6).astype(np.int64) * 151) & 255]
    slab_fade = np.clip(1.5 - fp / 0.3, 0, 1)
    wl = (0.58 + 0.04 * slab * slab_fade + 0.05 * grain) * (1 - 0.35 * joints)
    curb = np.zeros_like(x, dtype=np.float32)
    for m, c in ((my, in_x), (mx, in_y)):
        near_edge = box_filtered_stripes(m, fp, P, 0.2, sw - 0.2) + box_filtered_stripes(m, fp, P, 0.2, S - sw)
        curb = np.maximum(curb, near_edge * c)
    wl = wl * (1 - curb) + 0.75 * curb
    out[walk] = (wl[:, None] * np.array([1.0, 0.98, 0.95], np.float32))[walk]
    # open land outside the city
    grass = ~inside
    if grass.any():
        gl = 0.5 + 0.25 * grain[grass] + 0.2 * nz.fbm(x[grass] * 0.05, y[grass] * 0.05, fp[grass] * 0.05, 1.0, 3)
        out[grass] = gl[:, None] * np.array([0.38, 0.5, 0.25], np.float32)
    return out


def _sky(assets: SceneAssets, C, d, far):
    """Day and night sky colours for world rays `[N x 3]`: gradient + clouds on a plane at 800 m."""
    n = d / np.linalg.norm(d, axis=1, keepdims=True)
    el = np.clip(n[:, 2], 0, 1)[:, None]
    hor, zen = np.array([0.80, 0.85, 0.90], np.float32), np.array([0.36, 0.55, 0.86], np.float32)
    day = hor + (zen - hor) * np.sqrt(el)
    up = n[:, 2] > 0.02
    if up.any():
        s = (800.0 - C[2]) / n[up, 2]
        px, py = C[0] + s * n[up, 0], C[1] + s * n[up, 1]
        fp = s * 0.004
        cl = np.clip(assets.noise.fbm(px, py, fp, 1 / 400.0, 6) * 1.2 + 0.1, 0, 1)[:, None]
        day[up] = day[up] * (1 - 0.8 * cl) + 0.95 * 0.8 * cl
    night = np.array([0.07, 0.065, 0.07], np.float32) + (np.array([0.01, 0.015, 0.03], np.float32) - 0.07) * np.sqrt(el)
    return day.astype(np.float32), night.astype(np.float32)


def shade(assets: SceneAssets, intr: Intrinsics, R, t, depth, surf, d, far):
    """Day and night radiance images `[H x W x 3]` float32 of a ray-cast view."""
    H, W = depth.shape
    day, night = shade_rays(assets, intr, R, t, depth.reshape(-1), surf.reshape(-1), d.reshape(-1, 3), far)
    return day.reshape(H, W, 3), night.reshape(H, W, 3)


def shade_rays(assets: SceneAssets, intr: Intrinsics, R, t, s_all, q_all, d_all, far):
    """Day and night radiance `[N x 3]` of rays `d_all` `[N x 3]` that hit surfaces `q_all` `[N]`
    at z-depth `s_all` `[N]`; texture filtering uses the footprint of one pixel."""
    L = assets.layout
    C = -R.T @ t
    du, dv = R[0] / intr.fx, R[1] / intr.fy  # world change of the ray per pixel step in u / v
    day = np.zeros((len(s_all), 3), np.float32)
    night = np.zeros((len(s_all), 3), np.float32)
    hor_day, hor_night = np.array([0.80, 0.85, 0.90], np.float32), np.array([0.07, 0.065, 0.07], np.float32)
    ambient_night = np.array([0.05, 0.055, 0.07], np.float32)
    window_light = np.array([1.35, 1.05, 0.65], np.float32)

    sky = q_all == SKY
    if sky.any():
        day[sky], night[sky] = _sky(assets, C, d_all[sky], far)

    solid = ~sky
    idx = np.flatnonzero(solid)
    s, q, dd = s_all[idx], q_all[idx], d_all[idx]
    X = C[None, :] + s[:, None] * dd
    axis = np.where(q >= 0, L.axis[np.maximum(q, 0)], 2)
    Xu, Xv = _footprint(s, dd, du, dv, axis)
    albedo = np.zeros((len(idx), 3), np.float32)
    emis = np.zeros(len(idx), np.float32)
    light = np.empty(len(idx), np.float32)

    g = q == GROUND
    if g.any():
        fp = np.maximum(np.linalg.norm(Xu[g], axis=1), np.linalg.norm(Xv[g], axis=1))
        albedo[g] = _ground_albedo(assets, X[g, 0], X[g, 1], fp)
        light[g] = assets.ground_light
    wq = ~g
    if wq.any():
        qq = q[wq]
        k = np.arange(len(qq))
        tpm = L.texels_per_m
        ua, va = L.u_axis[qq], L.v_axis[qq]
        us, vs = L.u_sign[qq] * tpm, L.v_sign[qq] * tpm
        Xw, Xuw, Xvw = X[wq], Xu[wq], Xv[wq]
        U = us * (Xw[k, ua] - L.u_ref[qq]) + L.tex_origin[qq, 0]
        V = vs * (Xw[k, va] - L.v_ref[qq]) + L.tex_origin[qq, 1]
        dUu, dVu = us * Xuw[k, ua], vs * Xuw[k, va]
        dUv, dVv = us * Xvw[k, ua], vs * Xvw[k, va]
        fpt = np.maximum(np.hypot(dUu, dVu), np.hypot(dUv, dVv))
        lod = np.log2(np.maximum(fpt, 1e-6))
        tex = L.texture[qq]
        rgba = np.empty((len(qq), 4), np.float32)
        for ti in np.unique(tex):
            m = tex == ti
            rgba[m] = assets.texture(int(ti)).sample(U[m], V[m], lod[m])
        albedo[wq] = rgba[:, :3]
        emis[wq] = rgba[:, 3]
        # contact shadow at the foot of walls (no cast shadows otherwise)
        zf = Xw[:, 2]
        occl = np.where(L.kind[qq] == ROOF, 1.0, 1.0 - 0.3 * np.exp(-zf / 0.6))
        light[wq] = assets.quad_light[qq] * occl

    dist = s * np.linalg.norm(dd, axis=1)
    fog = (1.0 - np.exp(-3.0 * dist / far)).astype(np.float32)[:, None]
    sun = np.array([1.0, 0.98, 0.93], np.float32)
    dayc = albedo * (light[:, None] * sun)
    nightc = albedo * ambient_night + emis[:, None] * window_light * (0.35 + 0.65 * albedo)
    day[idx] = dayc * (1 - fog) + hor_day * fog
    night[idx] = nightc * (1 - fog) + hor_night * fog
    return day, night


def apply_condition(day: np.ndarray, night: np.ndarray, cond: Condition, rng: np.random.Generator) -> np.ndarray:
    """Photograph a radiance image under `cond`: `[H x W x 3]` uint8."""
    img = (night if cond.night else day) * (cond.exposure * np.asarray(cond.white_balance, np.float32))
    if cond.blur > 0:
        img = ndimage.gaussian_filter(img, (cond.blur, cond.blur, 0), mode="nearest")
    if cond.motion > 1:
        img = ndimage.uniform_filter1d(img, cond.motion, axis=1, mode="nearest")
    img = np.clip(img, 0, 1) ** (1.0 / cond.gamma)
    img = img * 255.0
    if cond.noise > 0:
        img = img + rng.normal(0.0, cond.noise, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def render_view(assets: SceneAssets, intr: Intrinsics, R: np.ndarray, t: np.ndarray,
                conditions: list[Condition], seed: int, far: float):
    """Render one pose under several conditions (geometry and textures are shared).
    Returns (depth `[H x W]` float32 z-depth, 0 where nothing within `far`; {name: uint8 image})."""
    depth, surf, d = render_geometry(assets, intr, R, t, far)
    day, night = shade(assets, intr, R, t, depth, surf, d, far)
    quads = [w[0] for w in _visible_quads(assets, intr, R, t, -R.T @ t, far)]
    antialias_edges(assets, intr, R, t, surf, day, night, far, quads)
    images = {}
    for i, c in enumerate(conditions):
        images[c.name] = apply_condition(day, night, c, np.random.default_rng([seed, i]))
    depth32 = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return depth32, images
