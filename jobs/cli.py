"""The `fuseloc` command line. Each subcommand lives in its own module, which exposes
`register(subparsers)`; it adds its parser and sets `func(args) -> int` on it. Modules keep
heavy imports inside their handlers so `fuseloc --help` stays fast.

One vocabulary of flags (jobs/cli_options.py holds the shared ones; tests/test_cli.py checks that
no option name has two meanings and no meaning two names):

- `--preset NAME` is the named configuration of the command itself (a pipeline for `run`, a
  build for `map build`, a scene for `scene make`, a service for `serve`, a global descriptor
  for `global extract`); its help says which kind. A component chosen inside another command is
  named by the component: `--feature`, `--global`, `--fusion`, `--localizer`, `--index`, `--scene`.
- `--config FILE` is the configuration file of the command itself (`run`: the config.json a run
  wrote; `serve`: a Serve config YAML).
- `--out` is where the command writes (a folder, or a file where the output is one file);
  `--feature-dir` a local features folder; `--global-descriptors` a global descriptors .npz;
  `--version` a codebook store version (`fuseloc --version` alone prints FuseLoc's).
- `-v/--verbose` and `-q/--quiet` are accepted before or after any subcommand.

Logging: FuseLoc's own messages at INFO; other libraries' (FAISS, Ray, pycolmap's glog, HTTP
clients) at WARNING, all through one handler on stderr. `-v`: ours at DEBUG, theirs at INFO
(`-vv`: DEBUG); `-q`: warnings only (theirs: errors).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from .. import __version__
from ..core.errors import FuseLocError

# Modules (relative to fuseloc) that contribute subcommands, in help order.
COMMAND_MODULES = [
    "jobs.map_cli",
    "jobs.evaluate_cli",
    "jobs.view_cli",
    "jobs.dataset_cli",
    "jobs.scene_cli",
    "jobs.global_cli",
    "jobs.localize_cli",
    "jobs.run_cli",
    "jobs.demo_cli",
    "jobs.codebook_cli",
    "jobs.batch_cli",
    "jobs.submission_cli",
    "jobs.serve_cli",
    "jobs.localize_images_cli",
    "jobs.infra_cli",
]

#: Third-party loggers that install their own console handlers (and do not propagate): their
#: console handlers are removed and their records go through ours (file handlers stay).
ROUTED_LOGGERS = ("ray", "ray.data", "ray.serve", "ray.train", "ray.tune")
#: pycolmap's glog threshold per verbosity (0 INFO, 1 WARNING, 2 ERROR); a GLOG_minloglevel set
#: by the user before FuseLoc started wins.
_USER_GLOG = "GLOG_minloglevel" in os.environ


VOCABULARY = """\
`fuseloc COMMAND --help` lists a command's options. A flag means the same in every command:
  --preset NAME          the command's own named configuration (run: a pipeline, map build: a
                         build, scene make: a scene, serve: a service, global extract: a global
                         descriptor); its help says which kind
  --config FILE          the command's own configuration file (run: a run's config.json,
                         serve: a Serve config YAML)
  --feature --global --fusion --localizer --index --scene NAME
                         a component's preset, chosen inside another command
  --out                  where the command writes (a folder, or the file when it writes one)
  --feature-dir          a local features folder; --global-descriptors a global descriptors .npz
  --version              a codebook store version (alone, `fuseloc --version`: FuseLoc's)
  -v/--verbose -q/--quiet  more or less log output, before or after the command
"""


def add_verbosity_args(p: argparse.ArgumentParser) -> None:
    """`-v/--verbose`, `-q/--quiet`; SUPPRESS defaults, so a subcommand's parser does not reset
    what was given before the subcommand."""
    p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                   help="more log output: FuseLoc's debug messages and other libraries' info (-vv: their debug)")
    p.add_argument("-q", "--quiet", action="count", default=argparse.SUPPRESS,
                   help="less log output: warnings and errors only")


def iter_parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command path, parser) for `parser` and every subcommand below it, depth first."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from iter_parsers(sub, (*path, name))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fuseloc",
        description="Visual localization by direct 2D-3D matching with fused local+global descriptors.",
        epilog=VOCABULARY, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"fuseloc {__version__}",
                        help="print FuseLoc's version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"fuseloc.{name}").register(sub)
    for _, p in iter_parsers(parser):
        add_verbosity_args(p)
        p.set_defaults(prog=p.prog)  # the innermost command's wins: "fuseloc map build"
    return parser


# ----------------------------------------------------------------------------- logging


class _Stderr(logging.StreamHandler):
    """A handler writing to whatever sys.stderr is at emit time (pytest swaps it per test)."""

    def __init__(self):
        super().__init__()

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ assigns it
        pass


class _Thresholds(logging.Filter):
    """FuseLoc's records from `ours` up, everyone else's from `theirs` up."""

    def __init__(self, ours: int, theirs: int):
        super().__init__()
        self.ours, self.theirs = ours, theirs

    def filter(self, record: logging.LogRecord) -> bool:
        own = record.name == "fuseloc" or record.name.startswith("fuseloc.")
        return record.levelno >= (self.ours if own else self.theirs)


_HANDLER: logging.Handler | None = None


def log_levels(verbosity: int) -> tuple[int, int]:
    """(FuseLoc's level, other libraries' level) for -v count minus -q count."""
    ours = logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG
    theirs = (logging.ERROR if verbosity < 0 else logging.WARNING if verbosity == 0
              else logging.INFO if verbosity == 1 else logging.DEBUG)
    return ours, theirs


def configure_logging(verbosity: int = 0) -> None:
    """One stderr handler for every logger at the levels `log_levels` gives; pycolmap's glog
    threshold follows (in this process and, through GLOG_minloglevel, in the processes it
    starts, Ray's local workers included). Idempotent: a second call replaces the first."""
    global _HANDLER
    ours, theirs = log_levels(verbosity)
    root = logging.getLogger()
    if _HANDLER is not None:
        root.removeHandler(_HANDLER)
    _HANDLER = _Stderr()
    _HANDLER.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S"))
    _HANDLER.addFilter(_Thresholds(ours, theirs))
    root.addHandler(_HANDLER)
    root.setLevel(theirs)
    logging.getLogger("fuseloc").setLevel(ours)
    route_third_party_logging()
    if not _USER_GLOG:
        glog = 0 if verbosity > 0 else 1 if verbosity == 0 else 2
        os.environ["GLOG_minloglevel"] = str(glog)
        if "pycolmap" in sys.modules:
            sys.modules["pycolmap"].logging.minloglevel = glog


def route_third_party_logging() -> None:
    """Send the ROUTED_LOGGERS' records through our handler instead of their own console
    handlers (for those already imported; `main` imports a Ray command's modules first)."""
    for name in ROUTED_LOGGERS:
        if name.split(".")[0] not in sys.modules:
            continue
        logger = logging.getLogger(name)
        for h in list(logger.handlers):
            if not isinstance(h, logging.FileHandler) and "File" not in type(h).__name__:
                logger.removeHandler(h)
        logger.propagate = True
        if name == "ray":
            logger.setLevel(logging.NOTSET)


#: Top-level modules of pyproject's optional extras: a command that needs a missing one says
#: which extra installs it (`pip install 'fuseloc[cluster]'`), instead of a traceback.
EXTRAS = {"ray": "cluster", "fastapi": "cluster", "starlette": "cluster", "multipart": "cluster",
          "python_multipart": "cluster", "skimage": "scene", "s3fs": "s3", "gcsfs": "gcs", "plotly": "viz"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(getattr(args, "verbose", 0) - getattr(args, "quiet", 0))
    try:
        for module in getattr(args, "third_party", ()):  # e.g. ray: imported now, so its logging is routed
            try:
                importlib.import_module(module)
            except ModuleNotFoundError:  # the command may not need it (map triangulate in process);
                pass                     # one that does fails below, naming the extra
        route_third_party_logging()
        return int(args.func(args) or 0)
    except FuseLocError as e:  # MissingDependencyError included: it names the weights wheel to install
        print(f"fuseloc: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        module = (e.name or "").split(".")[0]
        if module not in EXTRAS:
            raise
        print(f"fuseloc: error: `{args.prog}` needs {module}, which is not installed; install FuseLoc's "
              f"'{EXTRAS[module]}' extra: pip install 'fuseloc[{EXTRAS[module]}]'", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
