"""Aachen Day-Night v1.1 (Zhang et al.), as distributed on visuallocalization.net (the layout
hloc's `Aachen_v1_1` pipeline uses).

Expected layout:

    ROOT/images_upright/db/*.jpg, images_upright/sequences/..., images_upright/query/{day,night}/...
    ROOT/3D-models/aachen_v_1_1/{cameras,images,points3D}.{bin|txt}     COLMAP model of the map
    ROOT/queries/day_time_queries_with_intrinsics.txt                   hloc query lists
    ROOT/queries/night_time_queries_with_intrinsics.txt

Image names in the model and the query lists are relative to `images_upright/`. The model is
referenced where it is (not copied); day and night queries become one `queries.txt`. There
is no public ground truth: results go to the benchmark (storage.submission, basenames).
"""
from __future__ import annotations

import logging
from pathlib import Path

from ..colmap import read_model
from ..queries import read_query_list
from .common import CheckReport, missing_images, write_prepared

logger = logging.getLogger(__name__)

IMAGES = "images_upright"
MODEL = Path("3D-models") / "aachen_v_1_1"
QUERY_LISTS = (Path("queries") / "day_time_queries_with_intrinsics.txt",
               Path("queries") / "night_time_queries_with_intrinsics.txt")


def check_aachen(root: str | Path) -> CheckReport:
    """Inspect an Aachen v1.1 download (see module doc); every problem is named, nothing raises."""
    root = Path(root)
    report = CheckReport("aachen", root)
    if not report.require_dir(root, "dataset root"):
        return report
    images_ok = report.require_dir(root / IMAGES, "images")
    model = report.attempt(read_model, root / MODEL) if report.require_dir(root / MODEL, "COLMAP model") else None
    queries = []
    for path in QUERY_LISTS:
        if report.require_file(root / path, "query list with intrinsics"):
            entries = report.attempt(read_query_list, root / path)
            if entries is not None:
                queries += entries
                report.counts[path.name.replace("_with_intrinsics.txt", "")] = len(entries)
    if model is not None:
        report.counts["map images"] = model.num_images()
        report.counts["map points"] = model.num_points3D()
        if images_ok:
            report.missing(missing_images(root / IMAGES, (im.name for im in model.images.values())), "map images")
    if images_ok and queries:
        report.missing(missing_images(root / IMAGES, (q.name for q in queries)), "query images")
    names = [q.name for q in queries]
    if len(set(names)) != len(names):
        report.problem("a query is listed in both the day and the night list")
    return report


def prepare_aachen(root: str | Path, out_dir: str | Path) -> Path:
    """Prepare Aachen v1.1 in `out_dir`; returns its dataset.json (model referenced in place)."""
    root = Path(root)
    check_aachen(root).raise_for_problems()
    queries = [q for path in QUERY_LISTS for q in read_query_list(root / path)]
    return write_prepared(Path(out_dir), "aachen-v1.1", root / IMAGES, root / MODEL, queries)
