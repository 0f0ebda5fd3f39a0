"""Retrieval recall of the global descriptors (chooses the offline default).

Strecha: the three scenes in one database; in each scene images with i % 3 == 1 are queries,
the rest the database. A retrieved database image is *correct* for a query if it is from the
query's scene and among the query's 3 nearest database cameras by centre distance, counting
only cameras whose optical axis is within 45 degrees of the query's (`true_neighbours`).
Recall@k: share of queries with a correct image among the top k.

    .venv/bin/python bench/retrieval.py --presets gem-aliked vlad-aliked-64 --image-max 1024
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from fuseloc.pipeline.global_features.registry import get_global_extractor, global_config
from fuseloc.pipeline.global_features.retrieval import nearest_database_images
from fuseloc.pipeline.images import read_image

ROOT = Path(__file__).resolve().parents[1]
STRECHA = ROOT.parent / "shared" / "data" / "strecha"
SCENES = ["fountain-P11", "entry-P10", "Herz-Jesus-P25"]


def read_strecha_camera(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A Strecha `.camera` file -> (R camera-to-world [3 x 3], centre [3])."""
    rows = [list(map(float, l.split())) for l in path.read_text().splitlines() if l.strip()]
    return np.array(rows[4:7]), np.array(rows[7])


def strecha_set(root: Path, image_max: int):
    """-> (images, names, scene ids, centres [N x 3], viewing directions [N x 3], is_query [N])."""
    images, names, scene, centres, axes, query = [], [], [], [], [], []
    for s, sc in enumerate(SCENES):
        for p in sorted((root / sc / "images").glob("*.jpg")):
            i = int(p.stem)
            R, C = read_strecha_camera(root / sc / "gt_dense_cameras" / f"{p.name}.camera")
            im = Image.fromarray(read_image(p))
            im.thumbnail((image_max, image_max), Image.BILINEAR)
            images.append(np.asarray(im))
            names.append(f"{sc}/{p.name}")
            scene.append(s)
            centres.append(C)
            axes.append(R[:, 2])  # camera z axis in world frame
            query.append(i % 3 == 1)
    return images, names, np.array(scene), np.array(centres), np.array(axes), np.array(query)


def true_neighbours(q, db, scene, centres, axes, n: int = 3, max_angle: float = 45.0) -> set[int]:
    """Database indices counted as correct for query `q` (see the module docstring)."""
    cand = [j for j in db if scene[j] == scene[q]
            and np.degrees(np.arccos(np.clip(axes[j] @ axes[q], -1, 1))) < max_angle]
    cand.sort(key=lambda j: np.linalg.norm(centres[j] - centres[q]))
    return set(cand[:n])


def recall(ranked: np.ndarray, correct: list[set[int]], ks=(1, 5)) -> dict[int, float]:
    return {k: float(np.mean([len(set(r[:k]) & c) > 0 for r, c in zip(ranked, correct)])) for k in ks}


def evaluate(preset: str, images, db, qs, correct, resize_max: int | None, local_cache: dict):
    cfg = global_config(preset) if resize_max is None else global_config(preset, resize_max=resize_max)
    ex = get_global_extractor(cfg)
    t0 = time.perf_counter()
    local = None
    if cfg.name == "vlad":
        key = (cfg.local, cfg.local_max_keypoints, cfg.resize_max)
        if key not in local_cache:
            local_cache[key] = [ex._local(im, None) for im in images]
        local = local_cache[key]
        ex.fit(local=[local[j] for j in db])
    else:
        ex.fit([images[j] for j in db])
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    descs = np.stack([ex.extract(im, None if local is None else local[i]) for i, im in enumerate(images)])
    t_ext = (time.perf_counter() - t0) / len(images)
    idx, _ = nearest_database_images(descs[qs], descs[db], k=5)
    ranked = np.asarray(db)[idx]
    r = recall(ranked, correct)
    return r, ex.dim, t_fit, t_ext


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["gem-aliked", "vlad-aliked-64"])
    ap.add_argument("--image-max", type=int, default=1024, help="images are first downscaled to this longest side")
    ap.add_argument("--resize-max", type=int, default=None, help="override the presets' network input size")
    ap.add_argument("--root", type=Path, default=STRECHA)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    images, names, scene, centres, axes, query = strecha_set(args.root, args.image_max)
    db = [i for i in range(len(images)) if not query[i]]
    qs = [i for i in range(len(images)) if query[i]]
    correct = [true_neighbours(q, db, scene, centres, axes) for q in qs]
    print(f"Strecha: {len(db)} database, {len(qs)} queries, image max side {args.image_max}, "
          f"network resize_max {args.resize_max or 'preset'}")
    print("| preset | dim | R@1 | R@5 | fit s | extract s/img |")
    print("|---|---|---|---|---|---|")
    cache: dict = {}
    for p in args.presets:
        r, dim, tf, te = evaluate(p, images, db, qs, correct, args.resize_max, cache)
        print(f"| {p} | {dim} | {r[1]:.3f} | {r[5]:.3f} | {tf:.1f} | {te:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
