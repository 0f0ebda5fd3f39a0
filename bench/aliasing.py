"""The aliasing, shown: where do the query keypoints' nearest codebook neighbours lie?

    .venv/bin/python -m bench.aliasing                                   # city-small and strecha
    .venv/bin/python -m bench.aliasing --datasets city-small --out outputs/bench

Reuses what bench/fuseloc_benchmark.py cached in `OUT/<dataset>/` (map, feature store with the
query features, database and query global descriptors, codebooks); a codebook of the sweep
below that is missing there is built (one `build_codebook_stage`, seconds to a minute).

For every query keypoint, its fused descriptor (exactly the localizer's: `Localizer.fuse_query`,
light = the query's own global, heavy = its nearest database image's) is searched in the
codebook (k = 1, exact, the paper's matching) and the neighbour's 3D point is checked against
the query's ground-truth pose:

- outside frustum: `pipeline.viz.in_frustum(camera, gt_cam_from_world, xyz)` is false: the
  match cannot be right whatever the pose solver does; "chance" is the share of all codebook
  points outside that frustum (what a random neighbour would give);
- city only, "or too deep": also counted when the point lies deeper than the farthest surface the
  query sees (the maximum of its rendered depth map): invisible from there too;
- city only, the aliasing the scene was built for: the keypoint's true surface (rendered depth ->
  world point -> `CityLayout.surface_of_points`) is a street facade of design d; the neighbour
  lies on (a) the same facade quad, (b) another facade of the same design d (another place; of
  those, "same spot": facade coordinates (u, v) within 1 m, i.e. the very same texture spot of
  the copy), (c) anything else. Shares are of the keypoints whose true surface is a facade.

- correct, for contrast: the neighbour projects within 8 px (the benchmark's PnP threshold) of
  the keypoint under the true pose;
- Strecha only: the neighbour belongs to another site than the query's (the three sites are
  merged in one map; a point's site is that of its first observing image).

Tables per dataset: one row per codebook/variant (vanilla = lambda 1; light and heavy with the
paper's scaling and with unit scaling at lambda 0.5 / 0.7), per query condition on the city and
per site on Strecha.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.common import ROOT, markdown_table
from fuseloc.core.geometry import project, to_camera
from fuseloc.jobs.localize_set import (
    FEATURES_DIR,
    build_codebook_stage,
    global_path,
    pipeline_preset,
)
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.localize import Localizer, LocalizerConfig
from fuseloc.pipeline.viz import in_frustum

logger = logging.getLogger("aliasing")

FEATURE = dict(name="sift", max_keypoints=1024, resize_max=1024)  # as bench/fuseloc_benchmark.py
DATASETS = ("city-small", "strecha")
#: (label, fusion): vanilla, then the paper's scaling and unit scaling at lambda 0.5 / 0.7
FUSIONS: list[tuple[str, FusionConfig]] = [
    ("vanilla", FusionConfig(lambda_=1.0)),
    *[(f"paper l{l:g}", FusionConfig(lambda_=l)) for l in (0.5, 0.7)],
    *[(f"unit l{l:g}", FusionConfig(lambda_=l, global_scale="unit")) for l in (0.5, 0.7)],
]
SURFACE_TOL_QUERY_M = 0.1  # rendered depth, nearest pixel: the back-projected point is within cm
SURFACE_TOL_MAP_M = 0.25  # triangulated points: scene_geometry.py finds 82 % of points within 25 cm
SAME_SPOT_M = 1.0
CORRECT_PX = 8.0  # the benchmark's RANSAC-PnP threshold: a neighbour PnP could keep as an inlier


@dataclass
class Tally:
    """Counts over query keypoints, per condition."""

    counts: dict[str, dict[str, float]] = field(default_factory=dict)

    def add(self, condition: str, **values: float) -> None:
        for key in (condition, "all"):
            c = self.counts.setdefault(key, {})
            for k, v in values.items():
                c[k] = c.get(k, 0.0) + float(v)

    def share(self, condition: str, num: str, den: str) -> float:
        c = self.counts.get(condition, {})
        return 100.0 * c.get(num, 0.0) / max(c.get(den, 0.0), 1e-12)


def condition_of(name: str) -> str:
    """City: the query condition (`query/<condition>/q.png`); Strecha: the site (`<site>/images/x.jpg`)."""
    parts = name.split("/")
    return parts[1] if len(parts) > 2 and parts[0] == "query" else parts[0]


def point_sites(model_path: Path, point_ids: np.ndarray) -> np.ndarray:
    """`[P]` site (first folder of its first observing image's name) of each codebook point."""
    from fuseloc.storage.colmap import read_model

    rec = read_model(model_path)
    return np.array([rec.images[rec.points3D[int(p)].track.elements[0].image_id].name.split("/")[0]
                     for p in point_ids])


class CityTruth:
    """The rendered city's ground truth for query keypoints: depth maps and the layout."""

    def __init__(self, scene: Path, codebook_xyz: np.ndarray):
        from fuseloc.pipeline.scene.layout import FACADE, load_layout

        self.scene, self.layout, self.facade = scene, load_layout(scene / "scene.json"), FACADE
        self.map_quad = self.layout.surface_of_points(codebook_xyz, tol=SURFACE_TOL_MAP_M)  # [P]
        self.map_uv = self._uv(codebook_xyz, self.map_quad)

    def _uv(self, xyz: np.ndarray, quads: np.ndarray) -> np.ndarray:
        uv = np.full((len(xyz), 2), np.nan)
        on = quads >= 0
        uv[on] = self.layout.facade_coords(xyz[on], quads[on])
        return uv

    def keypoints(self, name: str, camera, cam_from_world, keypoints: np.ndarray):
        """Keypoints `[N x 2]` -> (true quad `[N]` (-3 where the pixel shows sky), uv `[N x 2]`,
        farthest visible depth of the image)."""
        from fuseloc.pipeline.scene import read_depth

        depth = read_depth(self.scene, name)
        h, w = depth.shape
        col = np.clip(np.floor(keypoints[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.floor(keypoints[:, 1]).astype(int), 0, h - 1)
        d = depth[row, col].astype(np.float64)
        rays = np.c_[camera.cam_from_img(keypoints), np.ones(len(keypoints))]  # z = 1
        world_from_cam = cam_from_world.inverse()
        xyz = to_camera(world_from_cam, rays * d[:, None])  # to_camera applies any Rigid3d
        quads = self.layout.surface_of_points(xyz, tol=SURFACE_TOL_QUERY_M)
        quads[d <= 0] = -3
        return quads, self._uv(xyz, quads), float(depth.max())

    def facade_keypoints(self, quads: np.ndarray) -> np.ndarray:
        return (quads >= 0) & (self.layout.kind[np.maximum(quads, 0)] == self.facade)


def analyse(dataset: str, out_root: Path, scene: Path | None) -> dict[str, Tally]:
    from fuseloc.storage.codebook_file import load_codebook, read_global_descriptors
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.queries import read_query_list

    out = out_root / dataset
    manifest = load_manifest(out / "data" / "dataset.json").check().resolve()
    base = pipeline_preset("vanilla").with_feature(**FEATURE)
    queries = read_query_list(manifest.queries)
    gt = read_poses(manifest.ground_truth)
    store = FeatureStore(out / FEATURES_DIR / base.feature.tag)
    db_globals = global_path(out, base.global_descriptor, "db")
    qglobal = read_global_descriptors(global_path(out, base.global_descriptor, "queries")).as_dict()
    model = out / f"map-{base.feature.tag}-{base.matcher.name}" / "model"
    local = {q.name: store.get(q.name) for q in queries}

    tallies: dict[str, Tally] = {}
    truth, per_query, sites = None, {}, None
    for label, fusion in FUSIONS:
        codebook = load_codebook(build_codebook_stage(model, base.feature, out / FEATURES_DIR, db_globals, fusion, out))
        if scene is not None and truth is None:
            truth = CityTruth(scene, codebook.xyz)
        if scene is None and sites is None:  # several sites in one map (Strecha): cross-site matches
            sites = point_sites(model, codebook.point_ids)
        for variant in (("light",) if fusion.lambda_ == 1.0 else ("light", "heavy")):
            method = label if fusion.lambda_ == 1.0 else f"{variant} {label}"
            localizer = Localizer(codebook, config=LocalizerConfig(variant=variant))
            tally = tallies[method] = Tally()
            for q in tqdm(queries, desc=f"{dataset} {method}", unit="query", leave=False):
                f = local[q.name]
                if not len(f):
                    continue
                fused = localizer.fuse_query(f, qglobal[q.name], q.camera, q.name).fused
                _, ids = localizer.index.search(fused, 1)
                nn = ids[:, 0]
                pose, cond = gt[q.name], condition_of(q.name)
                if q.name not in per_query:  # pose-only facts, the same for every codebook
                    chance = 1.0 - float(np.mean(in_frustum(q.camera, pose, codebook.xyz)))
                    per_query[q.name] = (chance, truth.keypoints(q.name, q.camera, pose, f.keypoints) if truth else None)
                chance, kp_truth = per_query[q.name]
                inside = in_frustum(q.camera, pose, codebook.xyz[nn])
                pix, _ = project(q.camera, pose, codebook.xyz[nn])
                with np.errstate(invalid="ignore"):  # NaN pixels: behind the camera, not correct
                    correct = np.linalg.norm(pix - f.keypoints, axis=1) <= CORRECT_PX
                values = dict(keypoints=len(nn), outside=np.sum(~inside), chance=chance * len(nn),
                              correct=np.sum(correct))
                if sites is not None:
                    values["other_site"] = np.sum(sites[nn] != q.name.split("/")[0])
                if kp_truth is not None:
                    quads, uv, far = kp_truth
                    deep = ~in_frustum(q.camera, pose, codebook.xyz[nn], max_depth=far)
                    fac = truth.facade_keypoints(quads)
                    mq = truth.map_quad[nn]
                    design = truth.layout.design
                    same_quad = fac & (mq == quads)
                    copy = fac & (mq >= 0) & (mq != quads) & (truth.layout.kind[np.maximum(mq, 0)] == truth.facade) \
                        & (design[np.maximum(mq, 0)] == design[np.maximum(quads, 0)])
                    spot = copy & (np.linalg.norm(truth.map_uv[nn] - uv, axis=1) <= SAME_SPOT_M)
                    values.update(deep=np.sum(deep), facade=np.sum(fac), same_quad=np.sum(same_quad),
                                  copy=np.sum(copy), spot=np.sum(spot))
                tally.add(cond, **values)
            logger.info("%s %s: %.1f %% of keypoints matched outside the true frustum", dataset, method,
                        tally.share("all", "outside", "keypoints"))
    return tallies


def format_dataset(dataset: str, tallies: dict[str, Tally]) -> str:
    first = next(iter(tallies.values()))
    conds = [c for c in first.counts if c != "all"] + ["all"]
    if len(conds) == 2:  # one condition only: just "all"
        conds = ["all"]
    n = int(first.counts["all"]["keypoints"])
    text = [f"### {dataset}", "",
            f"Nearest neighbour outside the query's true frustum, % of {n} query keypoints "
            f"(chance: share of the map outside the frustum):", ""]
    rows = [[m, *[f"{t.share(c, 'outside', 'keypoints'):.1f}" for c in conds]] for m, t in tallies.items()]
    rows.append(["chance", *[f"{first.share(c, 'chance', 'keypoints'):.1f}" for c in conds]])
    text += [markdown_table(["method", *conds], rows), ""]
    text += [f"For contrast, the neighbour is correct (projects within {CORRECT_PX:g} px of the keypoint under the "
             "true pose: a PnP inlier), %:", "",
             markdown_table(["method", *conds], [[m, *[f"{t.share(c, 'correct', 'keypoints'):.1f}" for c in conds]]
                                         for m, t in tallies.items()]), ""]
    if "other_site" in first.counts["all"]:
        text += ["Nearest neighbour on another site (the three sites share one map), %:", "",
                 markdown_table(["method", *conds], [[m, *[f"{t.share(c, 'other_site', 'keypoints'):.1f}" for c in conds]]
                                             for m, t in tallies.items()]), ""]
    if "facade" in first.counts["all"]:
        text += ["Outside the frustum or deeper than the farthest surface the query sees, %:", "",
                 markdown_table(["method", *conds], [[m, *[f"{t.share(c, 'deep', 'keypoints'):.1f}" for c in conds]]
                                             for m, t in tallies.items()]), ""]
        nf = int(first.counts["all"]["facade"])
        text += [f"Where the neighbour lies, for the {nf} keypoints whose true surface is a street facade "
                 f"({100 * nf / n:.0f} % of all), % (all conditions / per condition: same design elsewhere):", ""]
        head = ["method", "same facade", "same design, elsewhere", "... same spot (<= 1 m)", "other",
                *[f"elsewhere: {c}" for c in conds if c != "all"]]
        rows = []
        for m, t in tallies.items():
            same, copy, spot = (t.share("all", k, "facade") for k in ("same_quad", "copy", "spot"))
            rows.append([m, f"{same:.1f}", f"{copy:.1f}", f"{spot:.1f}", f"{100 - same - copy:.1f}",
                         *[f"{t.share(c, 'copy', 'facade'):.1f}" for c in conds if c != "all"]])
        text += [markdown_table(head, rows), ""]
    return "\n".join(text) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS), choices=DATASETS)
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench", help="bench/fuseloc_benchmark.py's --out")
    ap.add_argument("--scene", type=Path, default=ROOT / "outputs" / "city-small", help="the rendered city (depth, scene.json)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    for dataset in args.datasets:
        t = time.perf_counter()
        tallies = analyse(dataset, args.out, args.scene if dataset.startswith("city") else None)
        print(format_dataset(dataset, tallies), flush=True)
        logger.info("%s: %.0f s", dataset, time.perf_counter() - t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
