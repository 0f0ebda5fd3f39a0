"""Peak memory and throughput of local feature extraction, one fresh worker process per feature.

    .venv/bin/python -m bench.extraction                        # every feature, 1024 px, budget 2048 and unbounded
    .venv/bin/python -m bench.extraction --features aliked-n16 xfeat --budgets 2048 --images 2
    .venv/bin/python -m bench.extraction --agreement            # also: tiled vs whole-image features

Each (feature, budget) runs in its own subprocess (one torch thread) that does what an extraction
worker does: `extract_features` over real Strecha photographs (3072 x 2048, resized to
--resize-max) into a scratch feature store. It reports its own peak resident memory
(ru_maxrss), the CPU seconds per image (the model's load excluded) and the wall time. With one
thread, images/s per core = 1 / CPU-s per image. Budget 0 is unbounded (the extractors' own
batches, the behaviour before the budget). Writes the table into docs/extraction.md between
its markers (the rest of the file is kept) unless --no-write.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time

from bench.common import ROOT, STRECHA, load_average, markdown_table

DEFAULT_IMAGES = ["fountain-P11/images/0000.jpg", "entry-P10/images/0000.jpg",
                  "Herz-Jesus-P25/images/0000.jpg", "Herz-Jesus-P25/images/0010.jpg"]
DOC = ROOT / "docs" / "extraction.md"
BEGIN, END = "<!-- bench.extraction:begin -->", "<!-- bench.extraction:end -->"
#: the issue's bar: no extraction worker above this at 1024 px
LIMIT_MB = 2500


def worker(feature: str, budget: int, resize_max: int, names: list[str], threads: int) -> dict:
    """Runs in the subprocess: load the extractor once to time it, then extract `names`."""
    import resource

    import torch

    from fuseloc.pipeline.features import FeatureConfig, get_extractor
    from fuseloc.pipeline.features.extract import extract_features

    torch.set_num_threads(threads)
    config = FeatureConfig(feature, resize_max=resize_max, memory_budget_mb=budget or None)
    c0 = time.process_time()
    get_extractor(config)
    load_cpu = time.process_time() - c0
    with tempfile.TemporaryDirectory(prefix="bench-extraction-") as tmp:
        w0, c0 = time.perf_counter(), time.process_time()
        store = extract_features(STRECHA, names, config, tmp)  # loads the model again, as a worker does
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0 - load_cpu
        from fuseloc.storage.feature_store import FeatureStore

        keypoints = sum(len(FeatureStore(store).get(n)) for n in names) / len(names)
    return {"feature": feature, "budget": budget, "images": len(names), "keypoints": keypoints,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "cpu_s_per_image": cpu / len(names), "wall_s_per_image": wall / len(names), "load_cpu_s": load_cpu}


def agreement(feature: str, resize_max: int, budget: int, name: str) -> dict:
    """Tiled (within `budget`) vs whole-image features of one image: share of tiled keypoints
    within one resized pixel of a whole-image one, and their descriptors' cosine."""
    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    from fuseloc.pipeline.features import FeatureConfig, get_extractor
    from fuseloc.pipeline.features.budget import plan_tiles
    from fuseloc.pipeline.features.resize import resize_max_side
    from fuseloc.storage.images import read_image

    torch.set_num_threads(1)
    image = read_image(STRECHA / name)
    whole = get_extractor(FeatureConfig(feature, resize_max=resize_max, memory_budget_mb=None)).extract(image)
    tiled_extractor = get_extractor(FeatureConfig(feature, resize_max=resize_max, memory_budget_mb=budget))
    small, _ = resize_max_side(image, resize_max)
    tiles = plan_tiles(tiled_extractor.memory, budget, *small.shape[:2])
    tiled = tiled_extractor.extract(image)
    dist, idx = cKDTree(whole.keypoints).query(tiled.keypoints)
    near = dist < image.shape[1] / small.shape[1]
    cos = np.sum(tiled.descriptors[near] * whole.descriptors[idx[near]], axis=1)
    return {"feature": feature, "tiles": len(tiles), "within_1px": float(near.mean()),
            "cos_median": float(np.median(cos)), "cos_p5": float(np.percentile(cos, 5))}


def _run_worker(args, feature: str, budget: int) -> dict:
    cmd = [sys.executable, "-m", "bench.extraction", "--worker", feature, str(budget),
           "--resize-max", str(args.resize_max), "--threads", str(args.threads), "--image-names", *args.image_names]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{feature} (budget {budget}) failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _write_doc(text: str) -> None:
    body = f"{BEGIN}\n{text}\n{END}"
    old = DOC.read_text() if DOC.exists() else f"# Local feature extraction: memory and throughput\n\n{BEGIN}\n{END}\n"
    if BEGIN not in old or END not in old:
        old = old.rstrip() + f"\n\n{BEGIN}\n{END}\n"
    head, rest = old.split(BEGIN, 1)
    DOC.write_text(head + body + rest.split(END, 1)[1])


def main() -> None:
    from fuseloc.pipeline.features import FEATURES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", nargs="+", default=list(FEATURES), choices=list(FEATURES))
    parser.add_argument("--budgets", nargs="+", type=int, default=[2048, 0], metavar="MB",
                        help="memory budgets to run (0: unbounded)")
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--images", type=int, default=len(DEFAULT_IMAGES), help="how many of the default images")
    parser.add_argument("--image-names", nargs="+", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--agreement", action="store_true", help="also compare tiled with whole-image features")
    parser.add_argument("--agreement-budget", type=int, default=1300, metavar="MB",
                        help="budget of the tiled run (1300: two tiles at 1024 px)")
    parser.add_argument("--city-images", type=int, default=4680, help="images of the time projection")
    parser.add_argument("--cores", type=int, default=2, help="cores of the time projection")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/extraction.md")
    parser.add_argument("--worker", nargs=2, metavar=("FEATURE", "BUDGET"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.image_names = args.image_names or DEFAULT_IMAGES[: args.images]
    if args.worker:
        print(json.dumps(worker(args.worker[0], int(args.worker[1]), args.resize_max, args.image_names, args.threads)))
        return

    command = "python -m bench.extraction " + " ".join(sys.argv[1:])
    before = load_average()
    print(f"{len(args.image_names)} Strecha images (3072 x 2048) at {args.resize_max} px, {args.threads} torch "
          f"thread(s), one fresh process per row; {before}", flush=True)
    rows, results = [], []
    for feature in args.features:
        for budget in args.budgets:
            r = _run_worker(args, feature, budget)
            results.append(r)
            hours = args.city_images * r["cpu_s_per_image"] / args.cores / 3600
            row = [feature, f"{budget} MB" if budget else "unbounded", f"{r['peak_mb']:.0f}",
                   "yes" if r["peak_mb"] <= LIMIT_MB else "**no**", f"{r['cpu_s_per_image']:.2f}",
                   f"{1 / r['cpu_s_per_image']:.2f}", f"{r['wall_s_per_image']:.2f}", f"{r['keypoints']:.0f}",
                   f"{hours:.1f}"]
            rows.append(row)
            print("  ".join(row), flush=True)
    after = load_average()
    head = ["feature", "budget", "peak RSS MB", f"<= {LIMIT_MB} MB", "CPU-s / image", "images/s per core",
            "wall s / image", "keypoints", f"{args.city_images} images on {args.cores} cores, h"]
    table = markdown_table(head, rows)
    text = (f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} with `{command}`: "
            f"{len(args.image_names)} Strecha images (3072 x 2048: {', '.join(args.image_names)}) at "
            f"{args.resize_max} px, {args.threads} torch thread(s), one fresh worker process per row "
            f"(`extract_features` into a scratch store). Load average before: {before.split(' ', 2)[2]}, "
            f"after: {after.split(' ', 2)[2]} (a shared 2-core machine: wall times are not comparable, CPU "
            f"seconds much more so). The last column is CPU-s per image x {args.city_images} / {args.cores} "
            f"cores. Unbounded runs the images in the extractor's own batches (4 images, DISK 2; here "
            f"at most {len(args.image_names)}).\n\n{table}\n")
    if args.agreement:
        agree = []
        for feature in args.features:
            if FEATURES[feature].memory.over_budget != "tiles":
                continue
            a = agreement(feature, args.resize_max, args.agreement_budget, args.image_names[0])
            agree.append([feature, str(a["tiles"]), f"{a['within_1px']:.3f}", f"{a['cos_median']:.4f}",
                          f"{a['cos_p5']:.4f}"])
            print("  ".join(agree[-1]), flush=True)
        text += (f"\nTiles vs the whole image ({args.image_names[0]} at {args.resize_max} px, budget "
                 f"{args.agreement_budget} MB, 1024 keypoints): share of tiled keypoints within one resized "
                 f"pixel of a whole-image keypoint, and the cosine of their descriptors (1 tile: the image fits "
                 f"the budget whole).\n\n"
                 + markdown_table(["feature", "tiles", "within 1 px", "cosine median", "cosine 5th pct"], agree)
                 + "\n")
    print(table)
    if not args.no_write:
        _write_doc(text)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
