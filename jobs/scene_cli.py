"""`fuseloc scene ...`: render the embedded default scene (a procedural city) as a dataset.

    fuseloc scene make --preset tiny --seed 0 data/scene-tiny
    fuseloc scene presets
"""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("scene", help="render the embedded city scene (no downloads)")
    sub = parser.add_subparsers(dest="scene_command", metavar="ACTION", required=True)

    make = sub.add_parser("make", help="render a preset into OUT (images, depth, COLMAP model, queries, dataset.json)")
    make.add_argument("out", metavar="OUT", help="output folder")
    make.add_argument("--preset", default="tiny", metavar="NAME",
                      help="scene preset (`fuseloc scene presets` lists them; default: tiny)")
    make.add_argument("--seed", type=int, default=0, help="scene seed (layout, textures and noise; default: 0)")
    make.add_argument("--workers", type=int, default=None, metavar="N", help="render processes (default: all cores)")
    make.set_defaults(func=_make)

    presets = sub.add_parser("presets", help="list the presets and their sizes")
    presets.set_defaults(func=_presets)


def _make(args: argparse.Namespace) -> int:
    from ..pipeline.scene import make_scene

    print(make_scene(args.out, preset=args.preset, seed=args.seed, workers=args.workers))
    return 0


def _presets(args: argparse.Namespace) -> int:
    from ..pipeline.scene import PRESETS
    from ..pipeline.scene.layout import build_city
    from ..pipeline.scene.trajectories import database_poses

    for p in PRESETS.values():
        layout = build_city(p, 0)
        n_db = len(database_poses(layout, p))
        print(f"{p.name:<6} {p.width}x{p.height}  blocks {p.blocks[0]}x{p.blocks[1]}  {len(layout.designs)} designs "
              f"({p.num_landmarks} landmarks)  {n_db} database images  "
              f"{p.num_query_poses} query poses x {len(p.conditions)} conditions ({', '.join(p.conditions)})")
    return 0
