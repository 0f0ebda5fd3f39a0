"""The map-trained place descriptor's head on cached trunk views (docs/place-descriptor.md).

Training the head is cheap; describing 304 database images x V views with the trunk is not. Step
1 caches what `PlaceExtractor.fit` computes before training (the trunk views of the database
images, `trunk_views`) and the queries' trunk maps; step 2 trains the head on the cache with
PlaceTrainingConfig overrides and prints R@1 by pose (top-1 camera within 10 m and 45 deg of the
query's, `bench.oracle_retrieval.pose_close`) per condition for the k-means initialisation, the
trained head and the trained head with PCA-whitening, beside the oracle. Training sees the
database images and poses only.

    .venv/bin/python -m bench.place_descriptor cache --dataset outputs/city-small --out /tmp/place/views-city-small.pt
    .venv/bin/python -m bench.place_descriptor head --cache /tmp/place/views-city-small.pt --pca 256 \\
        --training '{"steps": 200, "batch_size": 32}'
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import load_average
from bench.oracle_retrieval import pose_close
from bench.retrieval import dataset_set


def cache(dataset: Path, out: Path, preset: str, seed: int, trunk_pool: int | None = None,
          views: int | None = None) -> None:
    from fuseloc.pipeline.global_features.place import PlaceExtractor
    from fuseloc.pipeline.global_features.place_training import PlaceTrainingConfig
    from fuseloc.pipeline.global_features.registry import global_config

    images, names, _, centres, axes, query, conds = dataset_set(dataset, 640)
    db, qi = np.flatnonzero(~query), np.flatnonzero(query)
    config = global_config(preset, seed=seed)
    config = config if trunk_pool is None else config.replace(trunk_pool=trunk_pool)
    ex = PlaceExtractor(config, PlaceTrainingConfig() if views is None else PlaceTrainingConfig(views=views))
    t = time.perf_counter()
    q = torch.cat([ex.trunk(images[i]).half() for i in qi])
    print(f"queries: {time.perf_counter() - t:.0f} s ({load_average()})", flush=True)
    t = time.perf_counter()
    v = ex.trunk_views((images[i] for i in db), len(db), ex.training.views, seed)
    print(f"trunk views {len(db)} x {ex.training.views}: {time.perf_counter() - t:.0f} s ({load_average()})", flush=True)
    torch.save({"q": q, "v": v, "centres": centres, "axes": axes, "query": query,
                "conds": [c or "db" for c in conds], "db": db, "qi": qi, "preset": preset, "seed": seed,
                "trunk_pool": config.trunk_pool, "names": names}, out)


def head(path: Path, training: dict, pca: int | None, pool: int = 1, save: Path | None = None) -> None:
    from fuseloc.pipeline.global_features.pca import apply_pca, fit_pca_whitening
    from fuseloc.pipeline.global_features.place import _head_class, kmeans_centres
    from fuseloc.pipeline.global_features.place_training import (
        DatabaseViews,
        PlaceTrainingConfig,
        deterministic,
        place_pairs,
        train_head,
    )
    from fuseloc.pipeline.global_features.registry import global_config

    c = torch.load(path, weights_only=False)
    db, qi, v, q = c["db"], c["qi"], c["v"], c["q"]
    centres, axes, conds = c["centres"], c["axes"], np.array(c["conds"])
    k = int(training.pop("num_clusters", global_config(c["preset"]).num_clusters))
    training.setdefault("views", v.shape[1])
    config = PlaceTrainingConfig(**training)
    if pool > 1:  # a cache of unpooled trunk maps
        v = torch.nn.functional.avg_pool2d(v.flatten(0, 1).float(), pool).half().unflatten(0, v.shape[:2])
        q = torch.nn.functional.avg_pool2d(q.float(), pool).half()
    groups = sorted(set(conds[qi]))
    close = np.array([[pose_close(centres[i], axes[i], centres[j], axes[j]) for j in db] for i in qi])

    def row(label, desc):
        top = (desc[qi] @ desc[db].T).argmax(1)
        ok = close[np.arange(len(qi)), top]
        print(f"| {label} | " + " | ".join(f"{ok[conds[qi] == g].mean():.2f}" for g in groups) + f" | {ok.mean():.2f} |",
              flush=True)

    trunk_pool = c.get("trunk_pool", 2)  # caches taken before it was recorded: the old constant
    print(f"{path}: {len(db)} database images x {v.shape[1]} views, trunk maps {list(v.shape[2:])} "
          f"(pooled {trunk_pool} x {trunk_pool}), {k} clusters; {config.to_json()}")
    print("| descriptor | " + " | ".join(groups) + " | all |\n" + "|---" * (len(groups) + 2) + "|")
    ok = close.any(1)
    print("| oracle | " + " | ".join(f"{ok[conds[qi] == g].mean():.2f}" for g in groups) + f" | {ok.mean():.2f} |")
    with deterministic(int(c["seed"]), config.threads):
        pos, neg = place_pairs(DatabaseViews(centres[db], axes[db]), config)
        net = _head_class()(v.shape[2], k)
        net.init_from_centres(kmeans_centres(v[:, 0].float().numpy(), k, int(c["seed"])))

        def describe():
            out = np.zeros((len(centres), k * v.shape[2]), np.float32)
            with torch.inference_mode():
                out[db] = np.concatenate([net(v[i:i + 32, 0].float()).numpy() for i in range(0, len(db), 32)])
                out[qi] = np.concatenate([net(q[i:i + 32].float()).numpy() for i in range(0, len(qi), 32)])
            return out

        row("k-means initialisation", describe())
        stats = train_head(net, v, pos, neg, config, int(c["seed"]))
        desc = describe()
    row(f"trained ({config.steps} steps)", desc)
    trained = desc
    if pca:
        desc = apply_pca(desc, fit_pca_whitening(desc[db], pca))
        row(f"trained + PCA-whitening {pca}", desc)
    if save is not None:  # the descriptors by image name, for comparisons beside other descriptors
        np.savez(save, names=np.array(c["names"]), descriptors=desc, trained=trained, query=c["query"])
    print(f"training: loss {stats['loss_start']:.2f} -> {stats['loss_end']:.2f}, {stats['seconds']:.0f} s ({load_average()})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="step", required=True)
    a = sub.add_parser("cache", help="trunk views of the database and trunk maps of the queries")
    a.add_argument("--dataset", type=Path, required=True)
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--preset", default="place-xfeat")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--trunk-pool", type=int, default=None, help="pool the trunk maps over N x N cells (default: the preset's)")
    a.add_argument("--views", type=int, default=None, help="views per database image (default: PlaceTrainingConfig's)")
    b = sub.add_parser("head", help="train the head on a cache and score it")
    b.add_argument("--cache", type=Path, required=True)
    b.add_argument("--training", default="{}", help="PlaceTrainingConfig overrides as JSON")
    b.add_argument("--pca", type=int, default=256)
    b.add_argument("--pool", type=int, default=1, help="average-pool the cached maps further (a cache of unpooled maps)")
    b.add_argument("--save", type=Path, default=None, help="npz of the final descriptors by image name")
    for p in (a, b):
        p.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    if args.step == "cache":
        cache(args.dataset, args.out, args.preset, args.seed, args.trunk_pool, args.views)
    else:
        head(args.cache, {"threads": args.threads, **json.loads(args.training)}, args.pca, args.pool, args.save)
    return 0


if __name__ == "__main__":
    sys.exit(main())
