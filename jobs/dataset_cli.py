"""`fuseloc dataset ...`: import datasets and inspect dataset manifests.

    fuseloc dataset import-strecha ../shared/data/strecha/fountain-P11 --out data/fountain
    fuseloc dataset info data/fountain/dataset.json
"""
from __future__ import annotations

import argparse

from .cli_options import add_manifest_arg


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

    info = sub.add_parser("info", help="print a dataset's paths and map statistics")
    add_manifest_arg(info)
    info.set_defaults(func=_info)
    from .datasets_cli import register_subcommands; register_subcommands(sub)  # noqa: E702  check, prepare (jobs/datasets_cli.py)


def _import_strecha(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..storage.strecha import import_strecha

    path = import_strecha([Path(s) for s in args.scene_dirs], args.out, query_every=args.query_every,
                          query_remainder=args.query_remainder, name=args.name)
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
