"""`make_scene`: render the embedded city into a dataset folder in the standard layout.

    OUT/images/db/*.png               database images (vehicle, several cameras)
    OUT/images/query/<condition>/*.png query images, the same poses under every condition
    OUT/depth/db/*.npy, depth/query/*.npy  z-depth `[H x W]` float32 per pose (0: sky / beyond far)
    OUT/model/                        COLMAP model: database poses, PINHOLE camera, no points
    OUT/queries.txt                   hloc query list with intrinsics
    OUT/queries_gt.txt                ground-truth cam_from_world of every query image
    OUT/scene.json                    layout: buildings, quads, facade design per quad, landmarks
    OUT/seen_points.npy               benchmark presets only: database-seen points `[N x 3]` (coverage.py)
    OUT/dataset.json                  the dataset manifest (returned)

Deterministic: the same preset and seed give the same bytes, whatever the number of workers
(every image depends only on its pose and its own noise seed; PNGs have no metadata).
"""
from __future__ import annotations

import ctypes
import json
import logging
import os
import pickle
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from PIL import Image

from ...core.errors import FuseLocError
from .layout import CityLayout, build_city
from .presets import ScenePreset, get_preset
from .render import (
    CONDITIONS,
    DATABASE_CONDITION,
    Condition,
    Intrinsics,
    SceneAssets,
    build_texture,
    render_view,
)
from .textures import MipTexture
from .coverage import database_seen_points, localizable_query_poses
from .trajectories import database_poses, query_poses

log = logging.getLogger(__name__)

PNG_OPTIONS = {"compress_level": 1, "optimize": False}  # fixed (same pixels -> same bytes); fast


def depth_path(out_dir: str | Path, image_name: str) -> Path:
    """Depth map of an image: `db/x.png` -> depth/db/x.npy; `query/<cond>/q.png` -> depth/query/q.npy
    (all conditions of a query pose share its geometry)."""
    parts = Path(image_name).parts
    if parts[0] == "query":
        parts = ("query", parts[-1])
    return Path(out_dir) / "depth" / Path(*parts).with_suffix(".npy")


def read_depth(out_dir: str | Path, image_name: str) -> np.ndarray:
    """`[H x W]` float32 z-depth of an image of a rendered scene (0 where nothing was hit)."""
    return np.load(depth_path(out_dir, image_name))


# ---------------------------------------------------------------------------------------------
# Work done in pool workers (module-level so it pickles; assets are loaded once per process)

_WORKER_ASSETS: dict[str, SceneAssets] = {}


def _init_worker() -> None:
    """Pool worker start-up: keep freed memory in the process (glibc; elsewhere a no-op). A view
    allocates and frees dozens of image-sized temporaries; by default glibc maps each afresh and
    the kernel faults in and zeroes its pages every time, about a sixth of the render time.
    Allocation strategy only: the images are the same."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
        libc.mallopt(m_mmap_threshold, 32 << 20)  # glibc's maximum; a view's arrays are smaller
        libc.mallopt(m_trim_threshold, 256 << 20)
        libc.mallopt(m_top_pad, 64 << 20)
    except (OSError, AttributeError):
        pass


def _build_texture(args) -> MipTexture:
    layout, i = args
    return build_texture(layout, i)


def _assets(cache: str) -> SceneAssets:
    """The assets of the scene in `cache` (a pickle of the layout and its textures), loaded
    once per process."""
    if cache not in _WORKER_ASSETS:
        with open(cache, "rb") as f:
            layout, textures = pickle.load(f)
        _WORKER_ASSETS.clear()
        _WORKER_ASSETS[cache] = SceneAssets(layout, textures)
    return _WORKER_ASSETS[cache]


def _render_task(args) -> str:
    cache, intr, pose, conditions, outputs, depth_file, noise_seed, far = args
    assets = _assets(cache)
    depth, images = render_view(assets, intr, pose.R, pose.t, conditions, noise_seed, far)
    for c in conditions:
        path = Path(outputs[c.name])
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(images[c.name]).save(path, format="PNG", **PNG_OPTIONS)
    depth_file = Path(depth_file)
    depth_file.parent.mkdir(parents=True, exist_ok=True)
    np.save(depth_file, depth)
    return pose.name


def _needed_textures(layout: CityLayout, poses) -> list[int]:
    """Textures of the quads that face some pose: roofs (every camera stands below them) and
    walls that only ever turn their back are skipped. A cheap test (nearly every wall faces
    some camera of a city-wide drive); a texture missed here would still be built on demand."""
    faced = np.zeros(layout.num_quads, bool)
    for pose in poses:
        faced |= layout.sign * (pose.center[layout.axis] - layout.coord) > 1e-9
    return sorted(set(layout.texture[faced].tolist()))


def _map(ex, fn, items, desc: str) -> list:
    from tqdm import tqdm

    it = map(fn, items) if ex is None else ex.map(fn, items, chunksize=1)
    return list(tqdm(it, total=len(items), desc=desc, disable=None))


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def make_scene(out_dir: str | Path, preset: str | ScenePreset = "tiny", seed: int = 0, workers: int | None = None) -> Path:
    """Render the procedural city of `preset` for `seed` into `out_dir` (layout in the module
    docstring) on `workers` processes (None: all cores; 1: in this process). Returns the path of
    the dataset manifest `out_dir/dataset.json`."""
    import pycolmap

    from ...core.geometry import rigid
    from ...storage.colmap import add_posed_image, write_model
    from ...storage.manifest import DatasetManifest, save_manifest
    from ...storage.poses import write_poses
    from ...storage.queries import QueryEntry, write_query_list

    p = get_preset(preset)
    conditions = [CONDITIONS[c] for c in p.conditions]
    workers = default_workers() if workers is None else max(1, int(workers))
    out = _prepare_output(Path(out_dir))
    t0 = time.perf_counter()
    layout = build_city(p, seed)
    intr = Intrinsics.from_fov(p.width, p.height, p.fov_deg)
    db = database_poses(layout, p)
    seen = seen_counts = None
    if p.query_placement == "near-database":  # a benchmark preset: queries that see mapped structure
        assets = SceneAssets(layout)  # geometry only: no texture is built
        seen = database_seen_points(layout, p, db, assets=assets)
        queries, seen_counts = localizable_query_poses(layout, p, seed, db, seen, assets=assets)
        del assets
    else:
        queries = query_poses(layout, p, seed)
    log.info("scene %s seed %d: %d quads, %d designs, %d database and %d x %d query images",
             p.name, seed, layout.num_quads, len(layout.designs), len(db), len(queries), len(conditions))

    tmp = Path(tempfile.mkdtemp(prefix="fuseloc-scene-"))
    # spawn, not fork: safe when the caller already runs threads (torch, Ray)
    ex = None
    if workers > 1:
        ex = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker)
    try:
        if ex is None:  # in this process: textures are built lazily, as views need them
            key = "<in-process>"
            _WORKER_ASSETS.clear()
            _WORKER_ASSETS[key] = SceneAssets(layout)
        else:  # workers build the textures once, in parallel; every worker then loads them
            needed = _needed_textures(layout, db + queries)
            built = _map(ex, _build_texture, [(layout, i) for i in needed], "textures")
            textures = [None] * (len(layout.designs) + len(layout.material_seeds))
            for i, tex in zip(needed, built):
                textures[i] = tex
            key = str(tmp / "textures.pkl")
            with open(key, "wb") as f:
                pickle.dump((layout, textures), f, protocol=pickle.HIGHEST_PROTOCOL)
            del textures
        tasks = []
        for i, pose in enumerate(db):
            tasks.append((key, intr, pose, [DATABASE_CONDITION],
                          {DATABASE_CONDITION.name: str(out / "images" / pose.name)},
                          str(depth_path(out, pose.name)), [seed, 3, i], p.far))
        for i, pose in enumerate(queries):
            outputs = {c.name: str(out / "images" / "query" / c.name / pose.name) for c in conditions}
            tasks.append((key, intr, pose, conditions, outputs,
                          str(depth_path(out, f"query/{pose.name}")), [seed, 4, i], p.far))
        _map(ex, _render_task, tasks, f"render {p.name}")
    finally:
        if ex is not None:
            ex.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
        _WORKER_ASSETS.clear()

    camera = pycolmap.Camera(model="PINHOLE", width=intr.width, height=intr.height, params=intr.params)
    rec = pycolmap.Reconstruction()
    for pose in db:
        add_posed_image(rec, pose.name, camera, rigid(pose.R, pose.t))
    write_model(rec, out / "model")
    entries, gt = [], {}
    for c in conditions:
        for pose in queries:
            name = f"query/{c.name}/{pose.name}"
            entries.append(QueryEntry(name, camera))
            gt[name] = rigid(pose.R, pose.t)
    write_query_list(entries, out / "queries.txt")
    write_poses(gt, out / "queries_gt.txt")
    js = scene_description(layout, p, intr, conditions, len(db), len(queries))
    if seen is not None:  # what the benchmark preset's queries were kept for
        np.save(out / SEEN_POINTS, seen.astype(np.float32))
        js["query_placement"] = {"rule": p.query_placement, "min_seen_points": p.min_seen_points,
                                 "seen_points": SEEN_POINTS, "num_seen_points": len(seen),
                                 "seen_counts": {q.name: n for q, n in zip(queries, seen_counts)}}
    (out / "scene.json").write_text(json.dumps(js, indent=1) + "\n")
    manifest = DatasetManifest(
        name=f"scene-{p.name}-seed{seed}", images=(out / "images").resolve(), model=(out / "model").resolve(),
        queries=(out / "queries.txt").resolve(), ground_truth=(out / "queries_gt.txt").resolve(),
    )
    path = save_manifest(manifest, out / "dataset.json")
    log.info("scene %s written to %s in %.1f s", p.name, out, time.perf_counter() - t0)
    return path


#: benchmark presets: the database-seen points `[N x 3]` float32 their queries were chosen by
SEEN_POINTS = "seen_points.npy"
OUTPUTS = ("images", "depth", "model", "queries.txt", "queries_gt.txt", "scene.json", "dataset.json", SEEN_POINTS)


def _prepare_output(out: Path) -> Path:
    """Create `out`, or clear an earlier scene there (so no stale image survives a smaller
    preset); refuse a non-empty folder that is not a scene."""
    if out.exists():
        if not out.is_dir():
            raise FuseLocError(f"scene output {out} exists and is not a folder")
        entries = {p.name for p in out.iterdir()}
        if entries and not (out / "scene.json").is_file():
            raise FuseLocError(f"scene output {out} is not empty and holds no earlier scene; choose another folder")
        for name in OUTPUTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def scene_description(layout: CityLayout, p: ScenePreset, intr: Intrinsics, conditions: list[Condition],
                      num_db: int, num_query_poses: int) -> dict:
    """scene.json: the layout plus how the images were taken and a summary of the aliasing."""
    js = layout.to_json()
    uses = layout.design_uses()
    shared = [d.id for d in layout.designs if len(uses[d.id]) > 1]
    js["camera"] = {"model": "PINHOLE", "width": intr.width, "height": intr.height, "params": intr.params}
    js["depth"] = "depth/<db|query>/<stem>.npy: z in the camera frame, float32, 0 where nothing within far"
    js["far"] = p.far
    js["conditions"] = {c.name: {k: v for k, v in c.__dict__.items() if k != "name"} for c in conditions}
    js["num_database_images"] = num_db
    js["num_query_poses"] = num_query_poses
    js["aliasing"] = {
        "num_designs": len(layout.designs),
        "num_landmarks": sum(d.landmark is not None for d in layout.designs),
        "num_shared_designs": len(shared),
        "facade_quads": int(sum(len(v) for v in uses.values())),
        "max_uses": max((len(v) for v in uses.values()), default=0),
        "mean_uses_of_shared": float(np.mean([len(uses[d]) for d in shared])) if shared else 0.0,
    }
    return js
