"""Exact ray casting of the city's axis-aligned quads and the ground plane, batched in numpy.

Every pixel's ray is intersected with the ground and with each quad that can cover it; the
nearest hit wins. What keeps this fast:

* culling: only quads that face the camera, lie within `far` and project into the image are
  cast, each over the pixel window its (near-clipped) projection covers;
* front to back: quads are cast nearest first, and a quad whose window is already entirely
  covered by nearer surfaces is skipped (the buildings of the next streets, behind the facades
  of this one);
* sub-pixel rays (the anti-aliasing samples on silhouettes) are cast as one batch of
  (ray, quad) pairs instead of ray by ray.

The winner of a pixel does not depend on the order quads are cast in: the nearest hit wins, and
on exact ties (rays through the edge two quads share) the lower surface id, with the ground (-1)
below every quad. So any order gives the same image.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SKY, GROUND = -2, -1
NEAR = 0.05  # near plane (m): quads are clipped to z >= NEAR before they are projected
EPS = 1e-7  # quads are hit up to this far (m) beyond their edges, so no ray slips between two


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
    def from_fov(cls, width: int, height: int, fov_deg: float) -> Intrinsics:
        f = width / 2 / np.tan(np.radians(fov_deg) / 2)
        return cls(width, height, float(f), float(f), width / 2.0, height / 2.0)

    @property
    def params(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy]


def quad_corners(layout) -> np.ndarray:
    """Corners of every quad `[Q x 4 x 3]`, in cyclic order around the quad."""
    lo, hi = layout.lo, layout.hi
    Q = layout.num_quads
    # the two in-plane axes of each quad, in increasing order
    others = np.array([[1, 2], [0, 2], [0, 1]])[layout.axis]
    corners = np.repeat(lo[:, None, :], 4, axis=1).copy()
    rows = np.arange(Q)
    for c, (sa, sb) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        for k, take_hi in ((0, sa), (1, sb)):
            ax = others[:, k]
            corners[rows, c, ax] = (hi if take_hi else lo)[rows, ax]
    return corners


@dataclass(frozen=True)
class QuadWindows:
    """The quads one camera may see, nearest first: quad ids `[K]`, pixel windows
    `[y0:y1, x0:x1]` (`[K]` each) that their projections cover, and `zmin` `[K]`, the smallest
    camera-frame z of each quad's visible part (0 for quads crossing the near plane: never culled)."""

    quad: np.ndarray
    x0: np.ndarray
    x1: np.ndarray
    y0: np.ndarray
    y1: np.ndarray
    zmin: np.ndarray

    def __len__(self) -> int:
        return len(self.quad)


def visible_quads(layout, corners: np.ndarray, intr: Intrinsics, R, t, far: float) -> QuadWindows:
    """Quads that face the camera, lie within `far`, and whose near-clipped projection meets the
    image, with their pixel windows (one pixel of margin beyond the projection, so sub-pixel
    samples of border pixels stay inside), sorted nearest first."""
    C = -R.T @ t
    facing = layout.sign * (C[layout.axis] - layout.coord) > 1e-9
    nearest = np.clip(C, layout.lo, layout.hi)
    close = np.linalg.norm(nearest - C, axis=1) < far
    cand = np.flatnonzero(facing & close)
    pc = corners[cand] @ R.T + t  # [K x 4 x 3] in the camera frame
    z = pc[..., 2]
    front = z > NEAR
    # near-plane clipping: the points where edges cross z = NEAR join the projected front corners
    nxt = np.roll(pc, -1, axis=1)
    zn = nxt[..., 2]
    cross = front != (zn > NEAR)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (NEAR - z) / (zn - z)
        P = np.concatenate([np.where(front[..., None], pc, np.nan),
                            np.where(cross[..., None], pc + s[..., None] * (nxt - pc), np.nan)], axis=1)
        px = intr.fx * P[..., 0] / P[..., 2] + intr.cx
        py = intr.fy * P[..., 1] / P[..., 2] + intr.cy
    ok = front.any(axis=1)
    cand, px, py, P, cross = cand[ok], px[ok], py[ok], P[ok], cross[ok]
    x0 = np.maximum(0, np.floor(np.nanmin(px, axis=1) - 0.5).astype(np.int64) - 1)
    x1 = np.minimum(intr.width, np.ceil(np.nanmax(px, axis=1) - 0.5).astype(np.int64) + 2)
    y0 = np.maximum(0, np.floor(np.nanmin(py, axis=1) - 0.5).astype(np.int64) - 1)
    y1 = np.minimum(intr.height, np.ceil(np.nanmax(py, axis=1) - 0.5).astype(np.int64) + 2)
    zmin = np.where(cross.any(axis=1), 0.0, np.nanmin(P[..., 2], axis=1))
    keep = (x1 > x0) & (y1 > y0)
    order = np.lexsort((cand[keep], zmin[keep]))
    return QuadWindows(*(a[keep][order] for a in (cand, x0, x1, y0, y1, zmin)))


def pixel_rays(intr: Intrinsics, R: np.ndarray) -> np.ndarray:
    """World directions `[H x W x 3]` (camera z component 1) through the pixel centres."""
    u = (np.arange(intr.width) + 0.5 - intr.cx) / intr.fx
    v = (np.arange(intr.height) + 0.5 - intr.cy) / intr.fy
    d = np.empty((intr.height, intr.width, 3))
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d @ R  # R^T d for every pixel


def _ground_hits(C: np.ndarray, dz: np.ndarray, norm: np.ndarray, far: float):
    """z-depth and surface of rays against the ground alone (SKY beyond `far` or upwards)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(dz < 0, -C[2] / dz, np.inf)
    ground = s * norm < far
    return np.where(ground, s, np.inf), np.where(ground, GROUND, SKY)


def _hit_quad(layout, q: int, C: np.ndarray, D: list, norm: np.ndarray, far: float):
    """Rays with world directions `D` (x, y, z component arrays) against quad `q`: their z-depth
    along the ray and whether they hit it (within `far`)."""
    a = layout.axis[q]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (layout.coord[q] - C[a]) / D[a]
        hit = (s > 0) & (s * norm < far)
    for b in range(3):
        if b != a:
            X = C[b] + s * D[b]
            hit &= (X >= layout.lo[q, b] - EPS) & (X <= layout.hi[q, b] + EPS)
    return s, hit


def cast_image(layout, intr: Intrinsics, R, t, far: float, windows: QuadWindows):
    """Ray-cast every pixel of a view. Returns (depth `[H x W]` float64, z in the camera frame,
    inf for sky; surface `[H x W]` int64: quad id, GROUND or SKY; ray directions `[3 x H x W]`)."""
    C = -R.T @ t
    d = pixel_rays(intr, R)
    norm = np.linalg.norm(d, axis=2)
    d = np.ascontiguousarray(np.moveaxis(d, 2, 0))  # [3 x H x W]: contiguous rows per component
    comps = list(d)
    depth, surf = _ground_hits(C, comps[2], norm, far)
    for q, x0, x1, y0, y1, zmin in zip(windows.quad.tolist(), windows.x0.tolist(), windows.x1.tolist(),
                                       windows.y0.tolist(), windows.y1.tolist(), windows.zmin.tolist()):
        win = np.s_[y0:y1, x0:x1]
        dw, sw = depth[win], surf[win]
        # every pixel here already sees something nearer than any point of q (the margin covers
        # the EPS slack of the hit test)
        if zmin > 0 and dw.max() < zmin - 1e-6 * (1.0 + zmin):
            continue
        s, hit = _hit_quad(layout, q, C, [c[win] for c in comps], norm[win], far)
        hit &= (s < dw) | ((s == dw) & (q < sw))
        np.copyto(dw, s, where=hit)
        np.copyto(sw, q, where=hit)
    return depth, surf, d


def cast_rays(layout, C: np.ndarray, d: np.ndarray, px: np.ndarray, py: np.ndarray, far: float,
              windows: QuadWindows):
    """Ray-cast a batch of rays `d` `[N x 3]` from C. The rays come in `N / P` groups of P, one
    ray per pixel (px, py) `[P]` in each (any sub-pixel sample of it): ray i belongs to pixel
    i % P, and is tested against the quads whose window holds that pixel, all (ray, quad) pairs
    at once. Returns (z-depth `[N]`, inf for sky; surface `[N]`)."""
    norm = np.linalg.norm(d, axis=1)
    depth, surf = _ground_hits(C, d[:, 2], norm, far)
    inside = ((px[None, :] >= windows.x0[:, None]) & (px[None, :] < windows.x1[:, None])
              & (py[None, :] >= windows.y0[:, None]) & (py[None, :] < windows.y1[:, None]))
    k, p = np.nonzero(inside)  # (window, pixel) pairs, then one pair per ray of the pixel
    groups = len(d) // len(px)
    k = np.tile(k, groups)
    r = (p[None, :] + len(px) * np.arange(groups)[:, None]).ravel()
    if len(r) == 0:
        return depth, surf
    q = windows.quad[k]
    a = layout.axis[q]
    D = d[r]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (layout.coord[q] - C[a]) / D[np.arange(len(r)), a]
        hit = (s > 0) & (s * norm[r] < far)
    X = C[None, :] + s[:, None] * D
    in_plane = np.arange(3)[None, :] != a[:, None]  # the quad's own axis is not bounds-tested
    within = (X >= layout.lo[q] - EPS) & (X <= layout.hi[q] + EPS)
    hit &= np.all(within | ~in_plane, axis=1)
    r, q, s = r[hit], q[hit], s[hit]
    if len(r) == 0:
        return depth, surf
    # nearest hit of every ray (lowest quad id on ties); it wins over the ground only if nearer
    order = np.lexsort((q, s, r))
    r, q, s = r[order], q[order], s[order]
    first = np.r_[True, r[1:] != r[:-1]]
    r, q, s = r[first], q[first], s[first]
    nearer = s < depth[r]
    depth[r[nearer]], surf[r[nearer]] = s[nearer], q[nearer]
    return depth, surf


def silhouette_pixels(surf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the pixels whose surface differs from a 4-neighbour's."""
    edge = np.zeros(surf.shape, bool)
    dx = surf[:, 1:] != surf[:, :-1]
    dy = surf[1:, :] != surf[:-1, :]
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    return np.nonzero(edge)
