"""Running FuseLoc on a Kubernetes cluster with KubeRay (`fuseloc.infra`).

- `manifests`: the RayJobs (map build, map update, batch evaluation) and the RayService (localization)
  manifests, generated from the same configuration objects the CLI uses (`ServeConfig`,
  `BuildConfig` presets); `fuseloc infra render` writes them to infra/kuberay/.
- `kuberay_schema`: a JSON-schema subset of KubeRay's ray.io/v1 CRDs plus the semantic checks
  the API server would do, for CI without a cluster (`fuseloc infra check`).

The container images are infra/docker/Dockerfile.cpu and Dockerfile.cuda (docs/deployment.md).
"""
