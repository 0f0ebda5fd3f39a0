"""`fuseloc serve`: the localization service (the client command is jobs/localize_images_cli.py).

    fuseloc serve stores/city --port 8000 --replicas 2                # loopback, latest version
    fuseloc serve stores/city --write-config serve.yaml                # the cluster's Serve config
    fuseloc serve --config serve.yaml                                  # run exactly that file
    fuseloc localize-images http://127.0.0.1:8000 data/images --queries queries.txt --out results.txt

`serve` deploys `serving.config.to_serve_config(...)` (the same Serve config `serve deploy` or
a RayService runs) on a local Ray instance and blocks until interrupted. `localize-images`
sends every image of an hloc query list to a running service and writes the poses in the
benchmark format (unlocalized queries get no line).
"""
from __future__ import annotations

import argparse
import logging

from .cli_options import add_localizer_args, add_ray_args, add_version_arg, localizer_config

logger = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the localization service (Ray Serve, HTTP)",
                              formatter_class=argparse.RawDescriptionHelpFormatter, description=__doc__)
    p.add_argument("codebook", nargs="?", default=None, metavar="CODEBOOK",
                   help="codebook: a .npz file, a store folder or a store URL (s3://...; or the map of --config)")
    p.add_argument("--config", default=None, metavar="YAML",
                   help="Serve config YAML to run as it is (as --write-config writes it)")
    p.add_argument("--preset", default=None, metavar="NAME",
                   help="service preset: default, autoscaling, features-only, city (default: default)")
    p.add_argument("--host", default=None, help="bind address (default: 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default: 8000)")
    p.add_argument("--replicas", type=int, default=None, metavar="N",
                   help="number of replicas (turns autoscaling off; default: the preset's)")
    add_version_arg(p, "default: the latest, followed as new ones are published")
    add_localizer_args(p, preset=None)
    p.add_argument("--write-config", default=None, metavar="YAML", help="write the Serve config and exit")
    add_ray_args(p, local_cluster=False)
    p.set_defaults(func=_serve)



def serve_config_from_args(args):
    """ServeConfig from --config / --preset, then the flags on top."""
    from ..core.errors import ConfigError
    from ..serving.config import read_serve_config, serve_preset

    config = read_serve_config(args.config) if args.config else serve_preset(args.preset or "default")
    if args.config and args.preset:
        raise ConfigError("give --config or --preset, not both")
    changes = {k: v for k, v in (("map", args.codebook), ("host", args.host), ("port", args.port),
                                 ("version", args.version)) if v is not None}
    changes["localizer"] = localizer_config(args, base=config.localizer)
    if args.replicas is not None:
        changes.update(num_replicas=args.replicas, autoscaling=False)
    config = config.replace(**changes)
    if not config.map:
        raise ConfigError("which map? give CODEBOOK (a codebook store folder, URL or .npz) or --config")
    return config


def _serve(args) -> int:
    import time
    from pathlib import Path

    from ..core.errors import FormatError
    from ..serving.config import write_serve_config
    from ..storage.codebooks import is_url

    config = serve_config_from_args(args)
    if not is_url(config.map):
        if not Path(config.map).exists():
            raise FormatError(config.map, None, "map: no such codebook store folder or .npz file")
        config = config.replace(map=str(Path(config.map).resolve()))  # replicas may run elsewhere
    if args.write_config:
        print(write_serve_config(config, args.write_config))
        return 0
    from ray import serve

    from ..serving.app import deploy
    from .ray_runtime import init_ray

    init_ray(address=args.address)
    url = deploy(config)
    print(f"serving {config.map} at {url} (docs: {url}/docs); Ctrl-C stops", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        serve.shutdown()
    return 0
