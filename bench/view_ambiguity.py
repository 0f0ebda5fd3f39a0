"""Which benchmark views no image can place: the query's whole view repeated at another place.

    .venv/bin/python -m bench.view_ambiguity --datasets small-bench small-bench-s1

The rendered city repeats facade designs on purpose (docs/benchmark.md). A query is *aliased*
when some database camera that is not a correct retrieval for it (not within 10 m and 45 deg,
bench/oracle_retrieval.py's rule) sees every facade design the query sees, in the same
left-to-right order, and the query sees no unique (landmark) facade. Whatever an image
descriptor or a 2D-3D matcher computes from the pixels, such a query has a second place that
shows the same designs side by side, so only evidence from outside the picture (a prior on
where the camera is) can choose; retrieval, the fused matching and pose verification all meet
the same twin. Views are ray-cast from the scene's layout (`scene.json`, the renderer's
geometry, at 1/4 resolution): a design counts when it covers at least `MIN_SHARE` of the
image; side walls, backs and roofs are tileable materials shared by every building and do not
count, nor do ground and sky.

Reported per scene: the share of aliased query poses, and over the day, underexposed and blur
queries of each group, VLAD's R@1 by pose (the database and query VLADs cached by
bench/fuseloc_benchmark.py) and the recall at (0.25 m, 2 deg) and precision of the benchmark's
fuseloc-heavy and local-only runs (their cached records, the default fusion).

Measured 2026-12-18 (SIFT, VLAD-64, the pcaw default; 330 day-like queries per seed):

| min share | scene | aliased poses | VLAD R@1 aliased / not | heavy recall aliased / not | heavy precision aliased / not |
|---|---|---|---|---|---|
| 0.02 | small-bench | 45 of 110 | 0.80 / 0.79 | 54.8 / 70.3 | 66.7 / 76.1 |
| 0.02 | small-bench-s1 | 43 of 110 | 0.62 / 0.90 | 57.4 / 88.1 | 64.3 / 94.2 |
| 0.05 | small-bench | 49 | 0.77 / 0.82 | 56.5 / 69.9 | 66.7 / 76.8 |
| 0.05 | small-bench-s1 | 55 | 0.70 / 0.87 | 69.7 / 82.4 | 73.7 / 92.6 |
| 0.10 | small-bench | 53 | 0.72 / 0.87 | 61.6 / 66.1 | 66.2 / 78.8 |
| 0.10 | small-bench-s1 | 55 | 0.77 / 0.81 | 78.8 / 73.3 | 80.7 / 85.3 |

What it says: 40-50 % of the query poses have a wrong-place database view with the same
designs in the same order. Heavy's wrong poses gather there (precision 64-74 % against 77-94 %
elsewhere at the 0.02 and 0.05 thresholds), and on seed 1 heavy reaches 94.2 % precision on the
other poses. But VLAD's retrieval misses are not confined to them: on seed 0 VLAD retrieves as
well on aliased as on other poses, and the split moves with the threshold. So the scene does
not force VLAD's errors: a place descriptor that reads more of the view is not ruled out
(docs/place-descriptor.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bench.fuseloc_benchmark import (
    BENCH_SCENES,
    ROOT,
    _score,
    bench_config,
    bench_out,
    bench_scene,
    condition_of,
    dataset_manifest,
    pose_of,
    query_flags,
    run_folder,
)

#: a facade design counts as seen when it covers at least this share of the image
MIN_SHARE = 0.02
#: ray-cast at 1/STRIDE of the image size (designs cover metres: the order survives)
STRIDE = 4
DAY_LIKE = ("day", "underexposed", "blur")


def design_sequence(assets, intr, R, t, far: float, min_share: float = MIN_SHARE) -> tuple[tuple[int, ...], bool]:
    """The facade designs a camera sees, left to right by their pixels' median column (each
    covering at least `min_share` of the image), and whether one of them is a landmark."""
    from fuseloc.pipeline.scene.render import render_geometry

    _, surf, _ = render_geometry(assets, intr, R, t, far)
    layout = assets.layout
    quad = surf[surf >= 0]
    cols = np.nonzero(surf >= 0)[1]
    design = layout.design[quad]
    facade = design >= 0
    design, cols = design[facade], cols[facade]
    seq, landmark = [], False
    for d in np.unique(design):
        sel = design == d
        if sel.sum() < min_share * surf.size:
            continue
        seq.append((float(np.median(cols[sel])), int(d)))
        landmark |= layout.designs[int(d)].landmark is not None
    return tuple(d for _, d in sorted(seq)), landmark


def contains_in_order(outer: tuple[int, ...], inner: tuple[int, ...]) -> bool:
    """`inner` is a subsequence of `outer` (every design, in the same order)."""
    it = iter(outer)
    return all(any(d == o for o in it) for d in inner)


def scene_groups(name: str, out_root: Path, min_share: float = MIN_SHARE) -> dict:
    """{"aliased": {pose: bool}, "twins": {pose: [wrong-place database views showing its designs]}}."""
    from bench.oracle_retrieval import centre_and_axis, pose_close
    from fuseloc.pipeline.scene.layout import load_layout
    from fuseloc.pipeline.scene.render import Intrinsics, SceneAssets
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.colmap import read_model

    scene = bench_scene(name)
    js = json.loads((scene / "scene.json").read_text())
    cam = js["camera"]
    intr = Intrinsics.from_fov(cam["width"] // STRIDE, cam["height"] // STRIDE,
                               float(np.degrees(2 * np.arctan(cam["width"] / (2 * cam["params"][0])))))
    assets = SceneAssets(load_layout(scene / "scene.json"))
    m = load_manifest(dataset_manifest(name, bench_out(name, out_root, None))).resolve()
    rec = read_model(m.model)
    db_poses = [im.cam_from_world() for im in sorted(rec.images.values(), key=lambda im: im.name)]
    db_ca = [centre_and_axis(p) for p in db_poses]
    db_seq = [design_sequence(assets, intr, p.rotation.matrix(), p.translation, js["far"], min_share)[0]
              for p in db_poses]
    gt = read_poses(m.ground_truth)
    first = {}
    for n in sorted(gt):
        first.setdefault(pose_of(n), n)
    aliased, twins = {}, {}
    for pose, n in first.items():
        p = gt[n]
        seq, landmark = design_sequence(assets, intr, p.rotation.matrix(), p.translation, js["far"], min_share)
        c, a = centre_and_axis(p)
        twins[pose] = [j for j, s in enumerate(db_seq) if not pose_close(c, a, *db_ca[j]) and contains_in_order(s, seq)]
        aliased[pose] = bool(seq) and not landmark and bool(twins[pose])
    return {"aliased": aliased, "twins": twins}


def vlad_hits(name: str, out_root: Path) -> dict[str, bool]:
    """{query: VLAD's top-1 is a correct retrieval}, from the benchmark's cached descriptors."""
    from bench.truncation_retrieval import load_scene_retrieval

    scene = load_scene_retrieval(name, out_root)
    return dict(zip(scene.names, scene.top1_correct()))


def scene_rows(name: str, out_root: Path, min_share: float = MIN_SHARE) -> tuple[list[list[str]], dict]:
    groups = scene_groups(name, out_root, min_share)
    hits = vlad_hits(name, out_root)
    out = bench_out(name, out_root, None)
    manifest = dataset_manifest(name, out)
    runs = {}
    for label, preset in (("local-only", "vanilla"), ("fuseloc-heavy", "fuseloc-heavy")):
        folder = out / run_folder(label, bench_config(preset, None).fusion)
        runs[label] = _score(manifest, folder / f"results-{label}.txt")[0]
    rows = []
    aliased = groups["aliased"]
    for flag, group in ((True, "aliased"), (False, "not aliased")):
        poses = [p for p, a in aliased.items() if a == flag]
        names = [n for n in hits if pose_of(n) in poses and condition_of(n) in DAY_LIKE]
        row = [name, group, f"{len(poses)} ({100 * len(poses) / len(aliased):.0f} %)", str(len(names)),
               f"{np.mean([hits[n] for n in names]):.2f}" if names else "n/a"]
        for evaluation in runs.values():
            _, within, ok, loc = query_flags(evaluation, names)
            rec = within[:, 0].mean() if len(names) else float("nan")
            prec = (ok & loc).sum() / max(loc.sum(), 1)
            row += [f"{100 * rec:.1f}", f"{100 * prec:.1f}"]
        rows.append(row)
    return rows, groups


def main(argv=None) -> int:
    from bench.common import markdown_table

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=list(BENCH_SCENES), choices=tuple(BENCH_SCENES))
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--min-share", type=float, default=MIN_SHARE,
                    help="share of the image a facade design must cover to count (default %(default)s)")
    args = ap.parse_args(argv)
    head = ["scene", "query poses", "poses (share)", "day-like queries", "VLAD R@1",
            "local-only 0.25m/2°", "local-only precision", "heavy 0.25m/2°", "heavy precision"]
    rows = []
    for name in args.datasets:
        r, groups = scene_rows(name, args.out, args.min_share)
        rows += r
        twins = [len(t) for p, t in groups["twins"].items() if groups["aliased"][p]]
        print(f"{name}: aliased poses have {np.median(twins) if twins else 0:.0f} twin database views (median)",
              file=sys.stderr)
    print(markdown_table(head, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
