"""Per-image CPU time of each local feature extractor (and LightGlue) on a real Strecha image.

    .venv/bin/python -m bench.features                      # all extractors, 1024 px, 1 thread
    .venv/bin/python -m bench.features --features sift xfeat --resize-max 640 --threads 2

Prints wall and process-CPU seconds per image (median over --repeat runs after one warm-up).
On a shared machine the wall time depends on the other jobs; the CPU time much less so.
"""
from __future__ import annotations

import argparse

import torch

from bench.common import ROOT, timed
from fuseloc.pipeline.features import FEATURES, FeatureConfig, get_extractor
from fuseloc.pipeline.matchers import LIGHTGLUE_WEIGHTS, MatcherConfig, get_matcher
from fuseloc.storage.images import read_image

DEFAULT_IMAGES = [ROOT.parent / "shared/data/strecha/fountain-P11/images" / f"000{i}.jpg" for i in (0, 1)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", nargs="+", default=sorted(FEATURES), choices=sorted(FEATURES))
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--lightglue", action="store_true", help="also time LightGlue on an image pair")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    images = [read_image(p) for p in DEFAULT_IMAGES]
    h, w = images[0].shape[:2]
    print(f"{w}x{h} -> longest side {args.resize_max}, max {args.max_keypoints} keypoints, "
          f"torch threads {args.threads}, median of {args.repeat} after a warm-up")
    print(f"{'feature':12s} {'dim':>4s} {'kpts':>5s} {'wall s':>7s} {'cpu s':>7s}  lightglue wall/cpu s")
    for name in args.features:
        config = FeatureConfig(name, max_keypoints=args.max_keypoints, resize_max=args.resize_max)
        extractor = get_extractor(config)
        extractor.extract(images[0])  # warm-up: allocator, oneDNN kernels
        features, wall, cpu = timed(lambda: extractor.extract(images[0]), args.repeat)
        line = f"{name:12s} {features.dim:4d} {len(features):5d} {wall:7.3f} {cpu:7.3f}"
        if args.lightglue and name in LIGHTGLUE_WEIGHTS:
            other = extractor.extract(images[1])
            matcher = get_matcher(MatcherConfig("lightglue", features=name))
            matcher.match(features, other)
            matches, wall, cpu = timed(lambda: matcher.match(features, other), args.repeat)
            line += f"  {wall:.3f}/{cpu:.3f} ({len(matches)} matches)"
        print(line, flush=True)


if __name__ == "__main__":
    main()
