"""`ServeConfig`: the localization service's configuration, shared by `fuseloc serve`, the tests
and the cluster. `to_serve_config()` turns it into a Ray Serve application config (the YAML
`serve build` writes and `serve deploy` / a KubeRay RayService reads), so what runs locally is
what a cluster deploys:

    >>> write_serve_config(ServeConfig(map="stores/city", num_replicas=2), "serve.yaml")  # doctest: +SKIP
    >>> config = read_serve_config("serve.yaml")                                         # doctest: +SKIP

The map and its version live in the deployment's `user_config`: changing them there (or
publishing a new version while `follow_latest` is on) hot-swaps the codebook in the running
replicas without a restart.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from ..core.configs import config_from_dict, config_to_dict
from ..core.errors import ConfigError, FormatError, FuseLocError, UnknownNameError
from ..pipeline.localize import LocalizerConfig, localizer_preset

APP_IMPORT_PATH = "fuseloc.serving.app:build_app"
DEPLOYMENT_NAME = "Localizer"
# The user_config keys: what a hot swap may change without restarting replicas.
USER_CONFIG_KEYS = ("map", "version", "follow_latest", "poll_interval_s")


@dataclass(frozen=True)
class ServeConfig:
    """The localization service.

    map: a codebook store folder (`storage.codebook_store`) or a reference `.npz` codebook.
    version: the store version to serve (None: the latest); follow_latest: with version None,
        replicas poll the store every `poll_interval_s` and hot-swap to a newly published one.
    localizer: the LocalizerConfig every replica runs (`pipeline.localize.LOCALIZER_PRESETS`,
        the same table `fuseloc run` and `fuseloc batch localize` use); its variant is the
        default one, a request's `variant` picks the other with the same settings. A
        covisibility vote needs the map model the codebook records (read once per replica).
    extract: load the map's local and global networks in each replica so clients may send
        images; without it only precomputed features are accepted.
    Limits (checked before any heavy work): max_body_bytes (413), max_keypoints (413; a features
        request may also carry at most twice the keypoints the map was built with),
        max_image_side / max_image_pixels (413).
    Time budgets: body_timeout_s (the whole body must arrive within it: 408), pnp_budget_s
        (RANSAC-PnP iterations capped to fit it, its answer given within it), request_timeout_s (the
        HTTP proxy's end-to-end limit: 408), keep_alive_timeout_s (idle connections), and
        max_queued_requests (requests waiting for a replica beyond it get 503 + Retry-After).
    Batching: `@serve.batch` of the codebook search with max_batch_size and
        batch_wait_timeout_s; max_ongoing_requests must be >= max_batch_size.
    Replicas: num_replicas, or with `autoscaling` between min_replicas and max_replicas
        keeping about target_ongoing_requests per replica. replica_cpus: CPUs reserved each.
    host / port / route_prefix / app_name: where it listens (loopback unless told otherwise).
    """

    map: str = ""
    version: str | None = None
    follow_latest: bool = True
    poll_interval_s: float = 5.0
    localizer: LocalizerConfig = field(default_factory=lambda: localizer_preset("light"))
    extract: bool = True
    max_body_bytes: int = 32 << 20
    max_keypoints: int = 16384
    max_image_side: int = 8192
    max_image_pixels: int = 40_000_000
    max_batch_size: int = 8
    batch_wait_timeout_s: float = 0.005
    max_ongoing_requests: int = 32
    max_queued_requests: int = 64
    body_timeout_s: float = 30.0
    pnp_budget_s: float = 2.0
    request_timeout_s: float = 120.0
    keep_alive_timeout_s: int = 5
    num_replicas: int = 1
    autoscaling: bool = False
    min_replicas: int = 1
    max_replicas: int = 4
    target_ongoing_requests: float = 4.0
    replica_cpus: float = 1.0
    health_check_period_s: float = 10.0
    health_check_timeout_s: float = 30.0
    host: str = "127.0.0.1"
    port: int = 8000
    route_prefix: str = "/"
    app_name: str = "fuseloc"

    def __post_init__(self):
        if not isinstance(self.localizer, LocalizerConfig):
            raise ConfigError(f"ServeConfig.localizer must be a LocalizerConfig, got {type(self.localizer).__name__}")
        for name in ("max_body_bytes", "max_keypoints", "max_image_side", "max_image_pixels", "max_batch_size",
                     "max_ongoing_requests", "max_queued_requests", "num_replicas", "min_replicas", "max_replicas",
                     "keep_alive_timeout_s"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ServeConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_ongoing_requests < self.max_batch_size:
            # docs/dependencies.md: a replica never fills a batch it may not hold requests for.
            raise ConfigError(f"ServeConfig.max_ongoing_requests ({self.max_ongoing_requests}) must be >= "
                              f"max_batch_size ({self.max_batch_size})")
        if self.autoscaling and not self.min_replicas <= self.max_replicas:
            raise ConfigError(f"ServeConfig: min_replicas {self.min_replicas} > max_replicas {self.max_replicas}")
        if not all(getattr(self, k) > 0 for k in ("body_timeout_s", "pnp_budget_s", "request_timeout_s")):
            raise ConfigError("ServeConfig: body_timeout_s, pnp_budget_s and request_timeout_s must be > 0")
        if not self.poll_interval_s > 0 or self.batch_wait_timeout_s < 0 or not self.replica_cpus > 0:
            raise ConfigError("ServeConfig: poll_interval_s and replica_cpus must be > 0, batch_wait_timeout_s >= 0")
        if not 0 < self.port < 65536:
            raise ConfigError(f"ServeConfig.port must be in 1..65535, got {self.port}")
        if not self.route_prefix.startswith("/"):
            raise ConfigError(f"ServeConfig.route_prefix must start with '/', got {self.route_prefix!r}")

    @property
    def variant(self) -> str:
        """The default variant (a request may ask for the other)."""
        return self.localizer.variant

    def localizer_config(self, variant: str) -> LocalizerConfig:
        """The query side this service runs for `variant`: `localizer` for that variant with one
        FAISS thread (replicas are the unit of parallelism, see replica_cpus)."""
        return self.localizer.replace(variant=variant, index=replace(self.localizer.index, num_threads=1))

    def replace(self, **changes) -> "ServeConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ServeConfig":
        try:
            return config_from_dict(cls, d)
        except FuseLocError as e:
            raise ConfigError(f"{e}; known fields: {', '.join(sorted(f.name for f in fields(cls)))}") from None

    def user_config(self) -> dict:
        """What replicas read in `reconfigure` (changing it hot-swaps the map)."""
        return {k: getattr(self, k) for k in USER_CONFIG_KEYS}

    def with_user_config(self, user_config: dict) -> "ServeConfig":
        unknown = sorted(set(user_config) - set(USER_CONFIG_KEYS))
        if unknown:
            raise ConfigError(f"user_config: unknown key(s) {unknown}; known: {', '.join(USER_CONFIG_KEYS)}")
        return replace(self, **user_config)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}{self.route_prefix.rstrip('/')}"


#: Named configurations (`fuseloc serve --preset`).
SERVE_PRESETS: dict[str, ServeConfig] = {
    "default": ServeConfig(),
    "autoscaling": ServeConfig(autoscaling=True, min_replicas=1, max_replicas=4),
    # precomputed features only: no networks in the replicas (smaller, faster to start)
    "features-only": ServeConfig(extract=False),
    # city-scale maps: the `light-city` localizer (IVF visiting 12 cells, RANSAC capped at 10^4
    # iterations, the covisibility vote); bench/load_test.py scores its recall beside the batch job's.
    "city": ServeConfig(localizer=localizer_preset("light-city")),
}


def serve_preset(name: str, **overrides) -> ServeConfig:
    if name not in SERVE_PRESETS:
        raise UnknownNameError("serve preset", name, SERVE_PRESETS)
    return SERVE_PRESETS[name].replace(**overrides)


def deployment_options(config: ServeConfig) -> dict:
    """Ray Serve deployment options of the Localizer deployment (config file and code agree)."""
    options = {
        "max_ongoing_requests": config.max_ongoing_requests,
        # beyond this many requests waiting for a replica, the proxy answers 503 with Retry-After
        "max_queued_requests": config.max_queued_requests,
        "backpressure_config": {"retry_after_s": 1.0},
        "user_config": config.user_config(),
        "health_check_period_s": config.health_check_period_s,
        "health_check_timeout_s": config.health_check_timeout_s,
        # One thread per replica for torch/FAISS/BLAS: the service scales by replicas, and
        # several threads per replica oversubscribe small machines (~10x slower extraction).
        "ray_actor_options": {"num_cpus": config.replica_cpus,
                              "runtime_env": {"env_vars": {"OMP_NUM_THREADS": "1"}}},
    }
    if config.autoscaling:
        options["autoscaling_config"] = {
            "min_replicas": config.min_replicas,
            "max_replicas": config.max_replicas,
            "target_ongoing_requests": config.target_ongoing_requests,
            "upscale_delay_s": 5.0,
            "downscale_delay_s": 60.0,
        }
    else:
        options["num_replicas"] = config.num_replicas
    return options


def http_options(config: ServeConfig) -> dict:
    """Ray Serve's HTTP options: where the proxy listens and its timeouts (uvicorn, as Serve
    runs it, has no header-read timeout: docs/wire-format.md)."""
    return {"host": config.host, "port": config.port, "request_timeout_s": config.request_timeout_s,
            "keep_alive_timeout_s": config.keep_alive_timeout_s}


def to_serve_config(config: ServeConfig) -> dict:
    """The Ray Serve config (ServeDeploySchema: http_options + one application) for `config`:
    the application is built by `fuseloc.serving.app:build_app` from `args` (the whole
    ServeConfig), and the deployment section repeats its options so operators can tune them."""
    if not config.map:
        raise ConfigError("ServeConfig.map is empty: which codebook store or .npz should the service load?")
    return {
        "proxy_location": "HeadOnly",
        "http_options": http_options(config),
        "applications": [{
            "name": config.app_name,
            "route_prefix": config.route_prefix,
            "import_path": APP_IMPORT_PATH,
            "args": {"config": config.to_dict()},
            "deployments": [{"name": DEPLOYMENT_NAME, **deployment_options(config)}],
        }],
    }


def from_serve_config(serve_config: dict, where: str = "<serve config>") -> ServeConfig:
    """The ServeConfig of a Serve config written by `to_serve_config` (possibly edited: the
    http_options and the deployment's user_config and replica settings win over `args`)."""
    apps = serve_config.get("applications") if isinstance(serve_config, dict) else None
    mine = [a for a in apps or [] if isinstance(a, dict) and a.get("import_path") == APP_IMPORT_PATH]
    if len(mine) != 1:
        raise FormatError(where, None, f"expected exactly one application with import_path {APP_IMPORT_PATH}")
    app = mine[0]
    args = (app.get("args") or {}).get("config")
    if not isinstance(args, dict):
        raise FormatError(where, None, "the application has no args.config mapping (a ServeConfig)")
    changes = dict(args)
    http = serve_config.get("http_options") or {}
    changes.update({k: http[k] for k in ("host", "port", "request_timeout_s", "keep_alive_timeout_s") if k in http})
    if "route_prefix" in app:
        changes["route_prefix"] = app["route_prefix"]
    if "name" in app:
        changes["app_name"] = app["name"]
    for dep in app.get("deployments") or []:
        if dep.get("name") != DEPLOYMENT_NAME:
            continue
        changes.update({k: v for k, v in (dep.get("user_config") or {}).items()})
        for key in ("num_replicas", "max_ongoing_requests", "max_queued_requests", "health_check_period_s",
                    "health_check_timeout_s"):
            if key in dep:
                changes[key] = dep[key]
        cpus = (dep.get("ray_actor_options") or {}).get("num_cpus")
        if cpus is not None:
            changes["replica_cpus"] = cpus
        auto = dep.get("autoscaling_config")
        if auto:
            changes.update(autoscaling=True, **{k: auto[k] for k in ("min_replicas", "max_replicas",
                                                                       "target_ongoing_requests") if k in auto})
    try:
        return ServeConfig.from_dict(changes)
    except (ConfigError, UnknownNameError, TypeError) as e:
        raise FormatError(where, None, f"invalid service configuration: {e}") from e


def write_serve_config(config: ServeConfig, path: str | Path) -> Path:
    """Write `to_serve_config(config)` as YAML (the file `fuseloc serve --config` and
    `serve deploy` read). Returns the path."""
    import yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# FuseLoc localization service (Ray Serve config; `fuseloc serve --config` or `serve deploy`)\n"
                    + yaml.safe_dump(to_serve_config(config), sort_keys=False), encoding="utf-8")
    return path


def read_serve_config(path: str | Path) -> ServeConfig:
    """Read a Serve config YAML back into a ServeConfig (FormatError names the file)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "no such file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        raise FormatError(path, None if line is None else line + 1, f"not valid YAML ({e})") from e
    return from_serve_config(data, str(path))


__all__ = ["ServeConfig", "SERVE_PRESETS", "serve_preset", "deployment_options", "http_options", "to_serve_config",
           "from_serve_config", "write_serve_config", "read_serve_config", "APP_IMPORT_PATH", "DEPLOYMENT_NAME"]
