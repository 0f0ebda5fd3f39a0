"""The `fuseloc` command line. Each subcommand lives in its own module, which exposes
`register(subparsers)`; it adds its parser and sets `func(args) -> int` on it. Modules keep
heavy imports inside their handlers so `fuseloc --help` stays fast."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ..core.errors import FuseLocError

# Modules (relative to fuseloc) that contribute subcommands, in help order.
COMMAND_MODULES = [
    "jobs.map_cli",
    "jobs.evaluate_cli",
    "jobs.dataset_cli",
    "jobs.scene_cli",
    "jobs.pipeline_cli",
    "jobs.codebook_cli",
    "jobs.batch_cli",
    "jobs.datasets_cli",
    "jobs.serve_cli",
    "jobs.infra_cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fuseloc",
        description="Visual localization by direct 2D-3D matching with fused local+global descriptors.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"fuseloc.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        return int(args.func(args) or 0)
    except FuseLocError as e:
        print(f"fuseloc: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
