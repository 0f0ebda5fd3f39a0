"""`fuseloc demo [OUT]`: local-only against FuseLoc on a city of look-alike facades (jobs/demo.py)."""
from __future__ import annotations


def _demo(args) -> int:
    from .demo import run_demo

    print(run_demo(args.out, scene=args.scene, seed=args.seed))
    return 0


def register(subparsers) -> None:
    d = subparsers.add_parser("demo", help="render a city of look-alike facades, build the map, compare local-only "
                                           "with FuseLoc light and heavy (table, query map, Figure 2)")
    d.add_argument("out", nargs="?", default="outputs/demo", metavar="OUT", help="output folder (default: outputs/demo)")
    d.add_argument("--scene", default="demo", metavar="NAME",
                   help="scene preset (`fuseloc scene presets`): demo, tiny, small, ... (default: demo)")
    d.add_argument("--seed", type=int, default=0, help="scene seed (layout, textures and noise; default: 0)")
    d.set_defaults(func=_demo)
