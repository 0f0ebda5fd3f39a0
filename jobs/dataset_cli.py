"""`fuseloc dataset ...`: import datasets, check and prepare benchmark downloads, inspect manifests.

    fuseloc dataset import-strecha ../shared/data/strecha/fountain-P11 --out data/fountain
    fuseloc dataset create --model sfm/sparse/0 --images sfm/images --queries queries.txt --out data/mine
    fuseloc dataset info data/fountain/dataset.json
    fuseloc dataset check aachen datasets/aachen_v1.1           # what is missing or malformed
    fuseloc dataset prepare aachen datasets/aachen_v1.1 --out data/aachen

`dataset check` exits 2 with the list of problems, 0 with a summary of counts.
"""
from __future__ import annotations

import argparse

from .cli_options import add_benchmark_arg, add_manifest_arg


def register(subparsers) -> None:
    parser = subparsers.add_parser("dataset", help="import datasets, inspect dataset manifests")
    sub = parser.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    imp = sub.add_parser("import-strecha", help="Strecha scenes -> COLMAP map + query list + ground truth + dataset.json")
    imp.add_argument("scene_dirs", nargs="+", metavar="SCENE_DIR",
                     help="Strecha scene folders (with images/ and gt_dense_cameras/)")
    imp.add_argument("--out", required=True, help="output folder")
    imp.add_argument("--query-every", type=int, default=3, metavar="EVERY",
                     help="query spacing (image i is a query when i %% EVERY == REMAINDER; default: 3)")
    imp.add_argument("--query-remainder", type=int, default=1, metavar="REMAINDER",
                     help="query offset (see --query-every; default: 1)")
    imp.add_argument("--name", default=None, help="dataset name (default: strecha-SCENE+SCENE...)")
    imp.set_defaults(func=_import_strecha)

    cr = sub.add_parser("create", help="your COLMAP model + images + hloc query list (+ ground truth) -> dataset.json",
                        description="Bring your own data: every path is checked, the manifest stores them relative "
                                    "to itself. `fuseloc run OUT/dataset.json` then maps and localizes; a model whose "
                                    "points2D are another feature's keypoints gets the run's features attached.")
    cr.add_argument("--model", required=True, metavar="MODEL", help="COLMAP model of the map (a folder, binary or text)")
    cr.add_argument("--images", required=True, metavar="DIR", help="images folder (the model's names are relative to it)")
    cr.add_argument("--queries", default=None, metavar="FILE", help="hloc query list (name MODEL WIDTH HEIGHT params...)")
    cr.add_argument("--ground-truth", default=None, metavar="FILE",
                    help="ground-truth poses (of the queries: name qw qx qy qz tx ty tz, cam_from_world; default: none)")
    cr.add_argument("--name", default=None, help="dataset name (default: the model's parent folder)")
    cr.add_argument("--out", required=True, help="output folder (gets dataset.json)")
    cr.set_defaults(func=_create)

    info = sub.add_parser("info", help="print a dataset's paths and map statistics")
    add_manifest_arg(info)
    info.set_defaults(func=_info)
    _register_benchmarks(sub)


def _import_strecha(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..storage.strecha import import_strecha

    path = import_strecha([Path(s) for s in args.scene_dirs], args.out, query_every=args.query_every,
                          query_remainder=args.query_remainder, name=args.name)
    print(path)
    return _info(argparse.Namespace(manifest=path))


def _create(args: argparse.Namespace) -> int:
    from ..storage.manifest import create_manifest

    path = create_manifest(args.out, args.model, args.images, args.queries, args.ground_truth, args.name)
    print(path)
    return _info(argparse.Namespace(manifest=path))


def _info(args: argparse.Namespace) -> int:
    from ..storage.colmap import model_stats, read_model
    from ..storage.manifest import load_manifest
    from ..storage.poses import read_poses
    from ..storage.queries import read_query_list

    m = load_manifest(args.manifest).check().resolve()
    print(f"dataset       {m.name}  ({m.source})")
    print(f"images root   {m.images}")
    print(f"model         {m.model}")
    for key, value in model_stats(read_model(m.model)).items():
        print(f"  {key:<28}{value:.3f}" if isinstance(value, float) else f"  {key:<28}{value}")
    queries = read_query_list(m.queries) if m.queries else []
    print(f"queries       {m.queries}  ({len(queries)})")
    if m.ground_truth:
        gt = read_poses(m.ground_truth)
        missing = sum(1 for q in queries if q.name not in gt)
        print(f"ground truth  {m.ground_truth}  ({len(gt)} poses, {missing} queries without one)")
    for scene, offset in m.world_offsets.items():
        print(f"world offset  {scene}: {list(offset)} m")
    return 0


# ----------------------------------------------------------------------------- benchmarks


def _register_benchmarks(dataset_subparsers) -> None:
    """`check` and `prepare`: the public benchmarks' downloads."""
    chk = dataset_subparsers.add_parser("check", help="inspect a benchmark download: what is missing or malformed",
                                        description="Exit 0 with a summary of counts, or 2 with every problem found.")
    add_benchmark_arg(chk)
    chk.add_argument("root", metavar="ROOT", help="root folder of the benchmark's download")
    _add_options(chk)
    chk.set_defaults(func=_check)

    prep = dataset_subparsers.add_parser("prepare", help="benchmark download -> FuseLoc dataset(s) (dataset.json)",
                                         description="Checks the download first; writes one dataset per Cambridge "
                                                     "scene or CMU slice (OUT/<scene>/, OUT/slice<N>/).")
    add_benchmark_arg(prep)
    prep.add_argument("root", metavar="ROOT", help="root folder of the benchmark's download")
    prep.add_argument("--out", required=True, help="output folder")
    _add_options(prep)
    prep.set_defaults(func=_prepare)


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", nargs="+", default=None, metavar="SCENE",
                   help="scene names (cambridge only; default: every scene folder found)")
    p.add_argument("--hloc-dir", default=None, metavar="DIR",
                   help="folder of hloc's models (cambridge only; default: "
                        "ROOT/CambridgeLandmarks_Colmap_Retriangulated_1024px)")
    p.add_argument("--slices", nargs="+", type=int, default=None, metavar="N",
                   help="slice numbers (cmu only; default: every slice folder)")


def _options(args: argparse.Namespace) -> dict:
    from ..core.errors import ConfigError

    given = {"scenes": args.scenes, "hloc_dir": args.hloc_dir, "slices": args.slices}
    allowed = {"cambridge": {"scenes", "hloc_dir"}, "cmu": {"slices"}}.get(args.benchmark, set())
    wrong = [k for k, v in given.items() if v is not None and k not in allowed]
    if wrong:
        raise ConfigError(f"--{wrong[0].replace('_', '-')} does not apply to {args.benchmark}")
    return {k: v for k, v in given.items() if v is not None}


def _check(args: argparse.Namespace) -> int:
    from ..storage.datasets import check_dataset

    report = check_dataset(args.benchmark, args.root, **_options(args))
    report.raise_for_problems()  # DatasetCheckError -> exit 2 with the list
    print(report.summary())
    return 0


def _prepare(args: argparse.Namespace) -> int:
    from ..storage.datasets import prepare_dataset

    for path in prepare_dataset(args.benchmark, args.root, args.out, **_options(args)):
        print(path)
    return 0
