"""Per-scene accuracy of every method in a benchmark run on the merged Strecha map.

`bench/fuseloc_benchmark.py` localizes the queries of the three Strecha scenes against one map
and reports the merged figures; the method's bar is per scene (every query within (0.25 m,
2 deg); median centre error at most 1 cm on fountain-P11 and Herz-Jesus-P25, 2 cm on entry-P10).
This reads that run's result files and scores each scene separately with the one evaluation.

    .venv/bin/python -m bench.strecha_per_scene [--run outputs/bench/strecha] [--data MANIFEST]

`--run` may also be a `fuseloc run --out` folder of the merged dataset (one subfolder per preset),
with `--data` naming the dataset (default: RUN/data).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from fuseloc.pipeline.evaluation import evaluate, format_pose_error
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.poses import read_poses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=Path("outputs/bench/strecha"))
    ap.add_argument("--data", type=Path, default=None, help="the merged dataset (default: RUN/data)")
    args = ap.parse_args()
    manifest = load_manifest(args.data or args.run / "data").resolve()
    gt = read_poses(manifest.ground_truth)
    scenes = sorted({name.split("/")[0] for name in gt})
    print("| method | " + " | ".join(f"{s}: in (0.25m, 2°) / median" for s in scenes) + " |")
    print("|---|" + "---|" * len(scenes))
    for results in sorted(args.run.glob("*/results-*.txt")):
        estimates = read_poses(results)
        cells = []
        for scene in scenes:
            sgt = {n: p for n, p in gt.items() if n.startswith(scene + "/")}
            ev = evaluate({n: p for n, p in estimates.items() if n in sgt}, sgt)
            cells.append(f"{round(ev.recall[0] * ev.num_queries)}/{ev.num_queries} / "
                         + format_pose_error(ev.median_translation_error_m, ev.median_rotation_error_deg))
        print(f"| {results.parent.name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
