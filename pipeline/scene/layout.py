"""City layout: a grid of blocks, each holding two rows of box buildings, as axis-aligned quads.

World frame: z up, ground plane z = 0, metres. Street corridors occupy [k*P, k*P + S) along both
axes (P = block + street), blocks the rest. Each building shows one street facade carrying a
*design*; designs are shared between distant buildings (perceptual aliasing) except for a few
unique *landmark* designs. Side walls, backs and roofs use tileable materials.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.errors import FormatError
from .presets import ScenePreset
from .textures import all_colour_photos

FACADE, SIDE, BACK, ROOF = 0, 1, 2, 3
KIND_NAMES = {FACADE: "facade", SIDE: "side", BACK: "back", ROOF: "roof"}
WIDTHS = (8.0, 10.0, 12.0, 14.0)  # facade width classes (m); blocks are packed with these
HEIGHTS = (9.0, 12.0, 15.0, 18.0)  # 3, 4, 5, 6 floors
LANDMARK_HEIGHTS = (24.0, 27.0, 30.0)
NUM_MATERIALS = 6  # wall materials; one more (the last) is the roof


@dataclass(frozen=True)
class Design:
    """A facade design: width x height metres, texture seed, and the landmark photo if unique."""

    id: int
    width: float
    height: float
    seed: int
    landmark: str | None = None


@dataclass
class CityLayout:
    """All surfaces of the city.

    Quad arrays, `[Q]` unless noted: `axis` (0: plane x = coord, 1: y = coord, 2: z = coord),
    `coord`, `sign` (+-1: the normal is sign * e_axis), `lo`/`hi` `[Q x 3]` bounding box (equal to
    coord along `axis`), `kind` (FACADE/SIDE/BACK/ROOF), `building`, `design` (-1 for
    materials), `texture` (index into designs, then materials), `tex_origin` `[Q x 2]` texel offset
    into tiled materials, and the texture mapping: u = u_sign * (X[u_axis] - u_ref) metres
    (to the right, seen from outside) and v = v_sign * (X[v_axis] - v_ref) (downwards).
    """

    preset: str
    seed: int
    block_size: float
    street_width: float
    sidewalk_width: float
    blocks: tuple[int, int]
    texels_per_m: float
    sun_dir: np.ndarray
    designs: list[Design]
    buildings: list[dict]
    axis: np.ndarray
    coord: np.ndarray
    sign: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    kind: np.ndarray
    building: np.ndarray
    design: np.ndarray
    texture: np.ndarray
    tex_origin: np.ndarray
    u_axis: np.ndarray
    u_sign: np.ndarray
    u_ref: np.ndarray
    v_axis: np.ndarray
    v_sign: np.ndarray
    v_ref: np.ndarray
    material_seeds: list[int] = field(default_factory=list)

    @property
    def period(self) -> float:
        return self.block_size + self.street_width

    @property
    def extent(self) -> tuple[float, float]:
        """City size (x, y) in metres, outer streets included."""
        return (self.blocks[0] * self.period + self.street_width, self.blocks[1] * self.period + self.street_width)

    @property
    def num_quads(self) -> int:
        return len(self.axis)

    def design_uses(self) -> dict[int, list[int]]:
        """design id -> quad ids where it appears."""
        uses: dict[int, list[int]] = {d.id: [] for d in self.designs}
        for q in np.flatnonzero(self.kind == FACADE):
            uses[int(self.design[q])].append(int(q))
        return uses

    def facade_coords(self, points: np.ndarray, quad_ids: np.ndarray) -> np.ndarray:
        """(u, v) metres of `[N x 3]` points on their quads `[N]` (right/down, from the quad's
        top-left corner seen from outside): `[N x 2]`. Two points on copies of a design with equal
        (u, v) look the same."""
        q = np.asarray(quad_ids)
        P = np.asarray(points, np.float64)
        idx = np.arange(len(q))
        u = self.u_sign[q] * (P[idx, self.u_axis[q]] - self.u_ref[q])
        v = self.v_sign[q] * (P[idx, self.v_axis[q]] - self.v_ref[q])
        return np.stack([u, v], axis=1)

    def surface_of_points(self, points: np.ndarray, tol: float = 0.05) -> np.ndarray:
        """Quad id of each `[N x 3]` world point (within `tol` m of the quad), -1 on the ground,
        -2 elsewhere: `[N]` int. Lets benchmarks tell whether a 3D point sits on a shared design."""
        P = np.asarray(points, np.float64)
        out = np.full(len(P), -2, np.int64)
        best = np.full(len(P), np.inf)
        for q in range(self.num_quads):
            a = self.axis[q]
            d = np.abs(P[:, a] - self.coord[q])
            inside = np.all((P >= self.lo[q] - tol) & (P <= self.hi[q] + tol), axis=1)
            m = inside & (d < tol) & (d < best)
            out[m], best[m] = q, d[m]
        out[(out == -2) & (np.abs(P[:, 2]) < tol)] = -1
        return out

    def to_json(self) -> dict:
        uses = self.design_uses()
        quads = []
        for q in range(self.num_quads):
            quads.append(
                {
                    "id": q,
                    "kind": KIND_NAMES[int(self.kind[q])],
                    "building": int(self.building[q]),
                    "design": int(self.design[q]),
                    "axis": int(self.axis[q]),
                    "coord": float(self.coord[q]),
                    "normal_sign": int(self.sign[q]),
                    "min": [float(x) for x in self.lo[q]],
                    "max": [float(x) for x in self.hi[q]],
                    "texture": int(self.texture[q]),
                    "tex_origin": [float(x) for x in self.tex_origin[q]],
                    "u": [int(self.u_axis[q]), int(self.u_sign[q]), float(self.u_ref[q])],
                    "v": [int(self.v_axis[q]), int(self.v_sign[q]), float(self.v_ref[q])],
                }
            )
        return {
            "format": "fuseloc-scene/1",
            "preset": self.preset,
            "seed": self.seed,
            "frame": "world z up, ground plane z = 0, metres; cameras in pycolmap convention",
            "block_size": self.block_size,
            "street_width": self.street_width,
            "sidewalk_width": self.sidewalk_width,
            "blocks": list(self.blocks),
            "extent": list(self.extent),
            "texels_per_m": self.texels_per_m,
            "sun_dir": [float(x) for x in self.sun_dir],
            "material_seeds": list(self.material_seeds),
            "designs": [
                {
                    "id": d.id, "width": d.width, "height": d.height, "seed": d.seed,
                    "landmark": d.landmark is not None, "landmark_photo": d.landmark,
                    "quads": uses[d.id],
                }
                for d in self.designs
            ],
            "landmarks": [d.id for d in self.designs if d.landmark is not None],
            "buildings": self.buildings,
            "quads": quads,
        }


def load_layout(path: str | Path) -> CityLayout:
    """Read a scene.json written by `make_scene` back into a CityLayout."""
    path = Path(path)
    try:
        js = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FormatError(path, getattr(e, "lineno", None), f"not a readable scene file: {e}") from None
    if js.get("format") != "fuseloc-scene/1":
        raise FormatError(path, None, f"unknown scene format {js.get('format')!r}")
    q = js["quads"]
    arr = lambda key, dt: np.array([x[key] for x in q], dt)  # noqa: E731
    return CityLayout(
        preset=js["preset"], seed=js["seed"], block_size=js["block_size"], street_width=js["street_width"],
        sidewalk_width=js["sidewalk_width"], blocks=tuple(js["blocks"]), texels_per_m=js["texels_per_m"],
        sun_dir=np.array(js["sun_dir"]),
        designs=[Design(d["id"], d["width"], d["height"], d["seed"], d["landmark_photo"]) for d in js["designs"]],
        buildings=js["buildings"],
        axis=arr("axis", np.int64), coord=arr("coord", np.float64), sign=arr("normal_sign", np.int64),
        lo=arr("min", np.float64).reshape(-1, 3), hi=arr("max", np.float64).reshape(-1, 3),
        kind=np.array([{v: k for k, v in KIND_NAMES.items()}[x["kind"]] for x in q], np.int64),
        building=arr("building", np.int64), design=arr("design", np.int64), texture=arr("texture", np.int64),
        tex_origin=arr("tex_origin", np.float64).reshape(-1, 2),
        u_axis=np.array([x["u"][0] for x in q], np.int64), u_sign=np.array([x["u"][1] for x in q], np.float64),
        u_ref=np.array([x["u"][2] for x in q], np.float64),
        v_axis=np.array([x["v"][0] for x in q], np.int64), v_sign=np.array([x["v"][1] for x in q], np.float64),
        v_ref=np.array([x["v"][2] for x in q], np.float64),
        material_seeds=js["material_seeds"],
    )


def _pack(rng: np.random.Generator, length: float) -> list[float]:
    """Facade widths from WIDTHS that sum exactly to `length`."""
    for _ in range(1000):
        out, rest = [], length
        while rest > 0:
            fits = [w for w in WIDTHS if w <= rest and (rest - w == 0 or rest - w >= min(WIDTHS))]
            if not fits:
                break
            w = float(rng.choice(fits))
            out.append(w)
            rest -= w
        if rest == 0:
            return out
    raise ValueError(f"cannot pack a block side of {length} m with widths {WIDTHS}")


def _assign(rng, order, centres, candidates, out: dict, min_sep: float) -> None:
    """Give each slot in `order` a candidate design: among those whose earlier copies are all at
    least `min_sep` m away (all candidates if none is), the one with the fewest uses so far,
    then the farthest. Copies of a design thus stand far apart and are used about equally."""
    placed: dict[int, list[np.ndarray]] = {}
    for i in order:
        c = centres[i]
        cands = candidates(i)
        dist = {d.id: min((float(np.linalg.norm(c - p)) for p in placed.get(d.id, [])), default=np.inf) for d in cands}
        far = [d for d in cands if dist[d.id] >= min_sep] or cands
        best = min(far, key=lambda d: (len(placed.get(d.id, [])), -min(dist[d.id], 4 * min_sep), float(rng.random())))
        out[i] = best.id
        placed.setdefault(best.id, []).append(c)


def build_city(preset: ScenePreset, seed: int) -> CityLayout:
    """Lay out the city of `preset` for `seed` (deterministic)."""
    rng = np.random.default_rng([seed, 1])
    B, S = preset.block_size, preset.street_width
    P = B + S
    nbx, nby = preset.blocks

    # 1. facade slots: two rows per block, rows along x or y at random
    slots = []  # (block, row_axis, along_lo, along_hi, depth_lo, depth_hi, facing_sign, width)
    for bx in range(nbx):
        for by in range(nby):
            x0, y0 = S + bx * P, S + by * P
            along_axis = int(rng.integers(2))  # 0: rows along x (facades face -y/+y)
            a0, d0 = (x0, y0) if along_axis == 0 else (y0, x0)
            for row, facing in ((0, -1), (1, +1)):
                dlo, dhi = d0 + row * B / 2, d0 + (row + 1) * B / 2
                a = a0
                for w in _pack(rng, B):
                    slots.append((bx, by, along_axis, a, a + w, dlo, dhi, facing, w))
                    a += w

    # 2. designs: landmarks (unique, tall, a mural photo) + regular designs reused far apart
    n_land = min(preset.num_landmarks, len(slots))
    land_slots = set(rng.choice(len(slots), size=n_land, replace=False).tolist()) if n_land else set()
    photos = list(all_colour_photos())
    rng.shuffle(photos)
    designs: list[Design] = []
    widths_needed = sorted({s[-1] for i, s in enumerate(slots) if i not in land_slots})
    for i in range(preset.num_designs):
        w = widths_needed[i % len(widths_needed)] if widths_needed else WIDTHS[0]
        designs.append(Design(i, w, float(rng.choice(HEIGHTS)), int(rng.integers(1 << 31))))
    slot_design = {}
    for k, i in enumerate(sorted(land_slots)):
        d = Design(len(designs), slots[i][-1], float(rng.choice(LANDMARK_HEIGHTS)), int(rng.integers(1 << 31)), photos[k % len(photos)])
        designs.append(d)
        slot_design[i] = d.id
    centre = lambda s: np.array([(s[3] + s[4]) / 2, (s[5] + s[6]) / 2])[:: 1 if s[2] == 0 else -1]  # noqa: E731
    _assign(rng, [i for i in rng.permutation(len(slots)).tolist() if i not in land_slots],
            [centre(s) for s in slots], lambda i: [d for d in designs[: preset.num_designs] if d.width == slots[i][-1]],
            slot_design, P)

    # exposed side walls at the block ends carry side designs (also reused), matched by height
    side_slots = []  # (slot index, axis, sign)
    for i, s in enumerate(slots):
        bx, by, along, alo, ahi, dlo, dhi, facing, w = s
        a0 = (S + bx * P) if along == 0 else (S + by * P)
        if designs[slot_design[i]].landmark is not None:
            continue
        if alo == a0:
            side_slots.append((i, along, -1))
        if ahi == a0 + B:
            side_slots.append((i, along, +1))
    first_side = len(designs)
    for h in HEIGHTS:
        for _ in range(preset.side_designs_per_height):
            designs.append(Design(len(designs), B / 2, h, int(rng.integers(1 << 31))))
    side_design: dict[tuple, int] = {}
    side_centre = []
    for i, ax, sg in side_slots:
        s = slots[i]
        c = centre(s).copy()
        c[ax] = (s[3] if sg < 0 else s[4])
        side_centre.append(c)
    tmp: dict[int, int] = {}
    _assign(rng, rng.permutation(len(side_slots)).tolist(), side_centre,
            lambda k: [d for d in designs[first_side:] if d.height == designs[slot_design[side_slots[k][0]]].height],
            tmp, P)
    for k, did in tmp.items():
        i, ax, sg = side_slots[k]
        side_design[(i, ax, sg)] = did

    # 3. buildings -> quads
    Q: dict[str, list] = {k: [] for k in ("axis", "coord", "sign", "lo", "hi", "kind", "building", "design", "texture",
                                         "tex_origin", "u_axis", "u_sign", "u_ref", "v_axis", "v_sign", "v_ref")}
    n_tex_designs = len(designs)
    roof_tex = n_tex_designs + NUM_MATERIALS
    buildings = []

    def add(axis, coord, sign, lo, hi, kind, b, design, tex, origin):
        Q["axis"].append(axis); Q["coord"].append(coord); Q["sign"].append(sign)
        Q["lo"].append(lo); Q["hi"].append(hi); Q["kind"].append(kind); Q["building"].append(b)
        Q["design"].append(design); Q["texture"].append(tex); Q["tex_origin"].append(origin)
        if axis == 2:  # roof: u along x, v along y
            ua, us, ur, va, vs, vr = 0, 1.0, lo[0], 1, 1.0, lo[1]
        else:
            h = 1 - axis  # horizontal in-plane axis; right (seen from outside) is -n x z
            right = sign if axis == 0 else -sign
            ua, us, ur = h, float(right), (lo[h] if right > 0 else hi[h])
            va, vs, vr = 2, -1.0, hi[2]
        for k, v in zip(("u_axis", "u_sign", "u_ref", "v_axis", "v_sign", "v_ref"), (ua, us, ur, va, vs, vr)):
            Q[k].append(v)

    for i, s in enumerate(slots):
        bx, by, along, alo, ahi, dlo, dhi, facing, w = s
        d = designs[slot_design[i]]
        hgt = d.height
        if along == 0:
            lo, hi = np.array([alo, dlo, 0.0]), np.array([ahi, dhi, hgt])
        else:
            lo, hi = np.array([dlo, alo, 0.0]), np.array([dhi, ahi, hgt])
        b = len(buildings)
        buildings.append({"id": b, "block": [bx, by], "min": lo.tolist(), "max": hi.tolist(), "design": d.id,
                          "landmark": d.landmark is not None})
        face_axis = 1 - along  # facades of rows along x face along y
        mat = lambda: n_tex_designs + int(rng.integers(NUM_MATERIALS))  # noqa: E731
        org = lambda: [float(rng.integers(0, 1024)), float(rng.integers(0, 1024))]  # noqa: E731
        for sign in (-1, +1):
            for ax in (0, 1):
                qlo, qhi = lo.copy(), hi.copy()
                coord = hi[ax] if sign > 0 else lo[ax]
                qlo[ax] = qhi[ax] = coord
                if ax == face_axis and sign == facing:
                    add(ax, coord, sign, qlo, qhi, FACADE, b, d.id, d.id, [0.0, 0.0])
                elif (i, ax, sign) in side_design:
                    sd = side_design[(i, ax, sign)]
                    add(ax, coord, sign, qlo, qhi, FACADE, b, sd, sd, [0.0, 0.0])
                else:
                    kind = BACK if ax == face_axis else SIDE
                    add(ax, coord, sign, qlo, qhi, kind, b, -1, mat(), org())
        qlo, qhi = lo.copy(), hi.copy()
        qlo[2] = qhi[2] = hgt
        add(2, hgt, +1, qlo, qhi, ROOF, b, -1, roof_tex, org())

    az = rng.uniform(0, 2 * np.pi)
    el = np.radians(rng.uniform(35, 55))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    f64 = lambda k: np.array(Q[k], np.float64)  # noqa: E731
    i64 = lambda k: np.array(Q[k], np.int64)  # noqa: E731
    return CityLayout(
        preset=preset.name, seed=seed, block_size=B, street_width=S, sidewalk_width=preset.sidewalk_width,
        blocks=(nbx, nby), texels_per_m=preset.texels_per_m, sun_dir=sun, designs=designs, buildings=buildings,
        axis=i64("axis"), coord=f64("coord"), sign=i64("sign"), lo=f64("lo").reshape(-1, 3), hi=f64("hi").reshape(-1, 3),
        kind=i64("kind"), building=i64("building"), design=i64("design"), texture=i64("texture"),
        tex_origin=f64("tex_origin").reshape(-1, 2), u_axis=i64("u_axis"), u_sign=f64("u_sign"), u_ref=f64("u_ref"),
        v_axis=i64("v_axis"), v_sign=f64("v_sign"), v_ref=f64("v_ref"),
        material_seeds=[int(x) for x in rng.integers(0, 1 << 31, NUM_MATERIALS + 1)],
    )
