"""`fuseloc localize-images URL IMAGES --queries LIST --out RESULTS`: localize every image of an
hloc query list with a running service and write the poses in the benchmark format
(unlocalized queries get no line).

    fuseloc localize-images http://127.0.0.1:8000 data/images --queries queries.txt --out results.txt
"""
from __future__ import annotations

import logging

from .cli_options import add_version_arg

logger = logging.getLogger(__name__)


def _localize_images(args) -> int:
    from concurrent.futures import ThreadPoolExecutor
    from pathlib import Path

    from tqdm import tqdm

    from ..core.errors import ConfigError, ImageReadError
    from ..serving.client import LocalizationClient
    from ..storage.poses import write_poses
    from ..storage.queries import read_query_list

    if args.concurrency < 1:
        raise ConfigError(f"--concurrency must be >= 1, got {args.concurrency}")
    if args.retries < 0:
        raise ConfigError(f"--retries must be >= 0, got {args.retries}")
    queries = read_query_list(args.queries)
    folder = Path(args.images)
    for q in queries:
        if not (folder / q.name).is_file():
            raise ImageReadError(folder / q.name, "no such file (query list entry)")
    with LocalizationClient(args.url, retries=args.retries) as client:
        client.health()

        def one(q):
            return client.localize_image(folder / q.name, q.camera, name=q.name, variant=args.variant,
                                         version=args.version)

        with ThreadPoolExecutor(args.concurrency) as pool:
            results = list(tqdm(pool.map(one, queries), total=len(queries), desc="localize", unit="query",
                                disable=len(queries) < 2))
    for r in results:
        if not r.localized:
            logger.info("%s not localized: %s", r.name, r.reason)
    path = write_poses({r.name: r.cam_from_world for r in results}, args.out)
    versions = sorted({r.info.get("map", {}).get("version", "?") for r in results})
    print(f"{sum(r.localized for r in results)}/{len(results)} localized (map version {', '.join(versions)}) -> {path}")
    return 0


def register(subparsers) -> None:
    q = subparsers.add_parser("localize-images", help="localize a folder of query images with a running service")
    q.add_argument("url", metavar="URL", help="service URL, e.g. http://127.0.0.1:8000")
    q.add_argument("images", metavar="IMAGES", help="images folder (the query names are relative to it)")
    q.add_argument("--queries", required=True, metavar="FILE",
                   help="hloc query list (name MODEL WIDTH HEIGHT params... per line)")
    q.add_argument("--out", required=True, help="output file (benchmark-format results: name qw qx qy qz tx ty tz)")
    q.add_argument("--variant", default=None, choices=("light", "heavy"),
                   help="localization variant (light or heavy; default: the service's)")
    add_version_arg(p=q, detail="the one that must answer; default: the one the service serves")
    q.add_argument("--concurrency", type=int, default=2, metavar="N", help="requests in flight (default: 2)")
    q.add_argument("--retries", type=int, default=3, metavar="N",
                   help="times a 503 (queue full, map loading) is retried after its Retry-After (default: 3)")
    q.set_defaults(func=_localize_images)
