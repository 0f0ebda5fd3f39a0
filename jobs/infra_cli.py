"""`fuseloc infra render|check`: the KubeRay manifests (infra/manifests.py, docs/deployment.md).

    fuseloc infra render --out infra/kuberay/                                   # the committed defaults
    fuseloc serve stores/city --replicas 4 --write-config serve.yaml            # tune the service locally...
    fuseloc infra render --serve-config serve.yaml --store s3://maps/city --out k8s/   # ...deploy the same
    fuseloc infra check infra/kuberay/

`render` writes rayjob-build-map.yaml, rayjob-update-map.yaml, rayjob-batch-eval.yaml and
rayservice-localization.yaml.
The RayService's serveConfigV2 is the Serve config `fuseloc serve` deploys for the same
ServeConfig, with the map set to the store the build job publishes to and the HTTP proxy bound
to the pod's address. `check` validates manifests against the KubeRay CRD schema subset and the
Serve config against Ray Serve's own schema; it exits 1 when any file has a problem.
"""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser("infra", help="KubeRay manifests: render them from the configuration, check them",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="infra_command", metavar="ACTION", required=True)
    r = sub.add_parser("render", help="write the RayJob / RayService manifests")
    r.add_argument("--out", default="infra/kuberay", help="output folder (default: infra/kuberay)")
    r.add_argument("--serve-config", default=None, metavar="YAML",
                   help="Serve config YAML (`fuseloc serve --config`, as `fuseloc serve --write-config` writes it; "
                        "default: the default ServeConfig)")
    r.add_argument("--serve-preset", default=None, metavar="NAME",
                   help="service preset (`fuseloc serve --preset`), instead of --serve-config: default, autoscaling, "
                        "features-only, city")
    r.add_argument("--store", default=None, help="codebook store (a URL every pod reaches; default: s3://fuseloc-maps/city)")
    r.add_argument("--secret", default=None, metavar="NAME",
                   help="Kubernetes Secret with the object-store credentials (default: fuseloc-object-store)")
    r.add_argument("--data-claim", default=None, metavar="NAME",
                   help="ReadWriteMany PVC mounted at /data (default: fuseloc-data)")
    r.add_argument("--image", default=None, help="CPU container image with a fixed tag (infra/docker/Dockerfile.cpu)")
    r.add_argument("--gpu-image", default=None, metavar="IMAGE",
                   help="CUDA container image with a fixed tag (infra/docker/Dockerfile.cuda)")
    r.set_defaults(func=_render)
    c = sub.add_parser("check", help="validate manifests (KubeRay CRD subset + Ray Serve schema)")
    c.add_argument("paths", nargs="*", default=["infra/kuberay"], metavar="PATH",
                   help="manifest files or folders (default: infra/kuberay)")
    c.set_defaults(func=_check)


def _render(args) -> int:
    from dataclasses import replace

    from ..core.errors import ConfigError
    from ..infra.manifests import CLUSTER_PRESETS, StorageConfig, render_manifests
    from ..serving.config import ServeConfig, read_serve_config, serve_preset

    if args.serve_config and args.serve_preset:
        raise ConfigError("give --serve-config or --serve-preset, not both")
    serve = (read_serve_config(args.serve_config) if args.serve_config
             else serve_preset(args.serve_preset) if args.serve_preset else ServeConfig())
    storage = StorageConfig(**{k: v for k, v in (("store_url", args.store), ("secret", args.secret),
                                                 ("data_claim", args.data_claim)) if v is not None})
    images = {k: v for k, v in (("image", args.image), ("gpu_image", args.gpu_image)) if v is not None}
    clusters = {name: replace(c, **images) for name, c in CLUSTER_PRESETS.items()}
    for path in render_manifests(args.out, storage, serve, clusters=clusters):
        print(path)
    return 0


def _check(args) -> int:
    from ..infra.kuberay_schema import check_files

    failed = 0
    for path, errors in check_files(args.paths).items():
        print(f"{path}: {'ok' if not errors else f'{len(errors)} problem(s)'}")
        for e in errors:
            print(f"  - {e}")
        failed += bool(errors)
    return 1 if failed else 0
