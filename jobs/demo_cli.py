"""`fuseloc demo [OUT]`: the whole method on the embedded city (jobs/demo.py), in a few minutes."""
from __future__ import annotations


def _demo(args) -> int:
    from .demo import run_demo

    print(run_demo(args.out, scene=args.scene, seed=args.seed))
    return 0


def register(subparsers) -> None:
    d = subparsers.add_parser("demo", help="render the tiny city, build the map, compare light / heavy / vanilla")
    d.add_argument("out", nargs="?", default="outputs/demo", metavar="OUT", help="output folder (default: outputs/demo)")
    d.add_argument("--scene", default="tiny", metavar="NAME", help="scene preset: tiny, small or city (default: tiny)")
    d.add_argument("--seed", type=int, default=0, help="scene seed (layout, textures and noise; default: 0)")
    d.set_defaults(func=_demo)
