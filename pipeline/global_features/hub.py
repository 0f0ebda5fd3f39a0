"""Published place-recognition models loaded the way their authors publish them: torch.hub.

A torch.hub model is code (`hubconf.py` and what it imports), so which code runs is decided by
the operator, never by a codebook store: a GlobalConfig (which may come from a store's meta)
may only *name* a published model of the allow-list `PUBLISHED_HUB_MODELS` (GitHub repo +
entry point + the keyword arguments that entry point takes), and the code comes from

- GitHub, through torch.hub (downloaded once into torch.hub's cache, `TORCH_HOME`), or
- a local copy the operator configured: `FUSELOC_HUB_DIRS=eigenplaces=/opt/hub/eigenplaces`
  (several joined by `os.pathsep`) in the environment of the command or of the cluster's
  workers (`register_hub_dir` from Python), for air-gapped clusters.

A config that names anything else (an unknown repo, a local folder, another entry point, a
keyword the entry point does not take, `hub_source="local"`) is refused with
`UntrustedHubModelError` before torch.hub is touched; `trust_repo` is never read from data.
The module the model's entry point returns maps a normalised `[B x 3 x H x W]` image batch to
`[B x G]`; the presets (`megaloc`, `eigenplaces`, `salad` in registry.py) carry each model's
documented input size and ImageNet normalisation. docs/deployment.md, "What a store may name".
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...core.errors import ConfigError, FuseLocError, MissingDependencyError
from ...core.features import LocalFeatures
from .backbones import image_to_tensor
from .base import GlobalConfig, GlobalExtractor, check_image, finish

logger = logging.getLogger(__name__)

HUB_DIRS_ENV = "FUSELOC_HUB_DIRS"


class UntrustedHubModelError(FuseLocError):
    """A global descriptor configuration names torch.hub code that the operator did not allow."""


@dataclass(frozen=True)
class HubModel:
    """One published model: its GitHub repo (`owner/name`), entry point, and the keyword
    arguments its entry point documents (the only ones a configuration may set)."""

    name: str
    repo: str
    entry: str
    kwargs: tuple[str, ...] = ()


#: The published models a configuration may name (matched by repo and entry point).
PUBLISHED_HUB_MODELS: dict[str, HubModel] = {m.name: m for m in [
    HubModel("megaloc", "gmberton/MegaLoc", "get_trained_model"),
    HubModel("eigenplaces", "gmberton/eigenplaces", "get_trained_model", ("backbone", "fc_output_dim")),
    HubModel("salad", "serizba/salad", "dinov2_salad"),
]}

_registered_dirs: dict[str, Path] = {}


def register_hub_model(model: HubModel) -> None:
    """Operator side: allow one more published model (code, not data: call it from the
    deployment's own code, never with values read from a store)."""
    PUBLISHED_HUB_MODELS[model.name] = model


def register_hub_dir(name: str, path: str | Path | None) -> None:
    """Operator side: load published model `name` from the local copy at `path` (a folder with
    its hubconf.py) instead of GitHub; None forgets it. `FUSELOC_HUB_DIRS` does the same from the
    environment (and reaches Ray workers started with it)."""
    if name not in PUBLISHED_HUB_MODELS:
        raise ConfigError(f"no published hub model {name!r}; known: {', '.join(sorted(PUBLISHED_HUB_MODELS))}")
    if path is None:
        _registered_dirs.pop(name, None)
    else:
        _registered_dirs[name] = Path(path).expanduser().absolute()


def hub_dirs() -> dict[str, Path]:
    """name -> local copy, from `FUSELOC_HUB_DIRS` (`name=/path` entries joined by os.pathsep)
    and `register_hub_dir` (which wins)."""
    out: dict[str, Path] = {}
    for entry in filter(None, (e.strip() for e in os.environ.get(HUB_DIRS_ENV, "").split(os.pathsep))):
        name, sep, path = entry.partition("=")
        if not sep or not path:
            raise ConfigError(f"{HUB_DIRS_ENV}: expected name=/path entries joined by {os.pathsep!r}, got {entry!r}")
        if name.strip() not in PUBLISHED_HUB_MODELS:
            raise ConfigError(f"{HUB_DIRS_ENV}: no published hub model {name.strip()!r}; known: "
                              f"{', '.join(sorted(PUBLISHED_HUB_MODELS))}")
        out[name.strip()] = Path(path.strip()).expanduser().absolute()
    out.update(_registered_dirs)
    return out


def published_model(config: GlobalConfig) -> HubModel:
    """The allow-listed model `config` names, or UntrustedHubModelError saying why not."""
    known = ", ".join(f"{m.name} ({m.repo}:{m.entry})" for m in PUBLISHED_HUB_MODELS.values())
    if not config.hub_repo or not config.hub_entry:
        raise FuseLocError("hub global descriptor: set hub_repo and hub_entry (or use a preset: "
                           f"{', '.join(PUBLISHED_HUB_MODELS)})")
    repo = str(config.hub_repo)
    matches = [m for m in PUBLISHED_HUB_MODELS.values() if m.repo.lower() == repo.lower()]
    if not matches:
        local = repo.startswith((".", "/", "~")) or repo.count("/") != 1 or Path(repo).exists()
        what = "a local folder" if local else "a GitHub repo that is not on the allow-list"
        raise UntrustedHubModelError(
            f"refusing torch.hub model {repo!r} ({what}): a configuration (e.g. a codebook's recorded global "
            f"descriptor) may only name a published model: {known}. Local copies are the operator's to give: "
            f"{HUB_DIRS_ENV}=<name>=/path/to/clone")
    model = next((m for m in matches if m.entry == config.hub_entry), None)
    if model is None:
        raise UntrustedHubModelError(f"refusing torch.hub entry point {config.hub_entry!r} of {repo}: allowed: "
                                     f"{', '.join(m.entry for m in matches)}")
    if config.hub_source != "github":
        raise UntrustedHubModelError(
            f"refusing hub_source={config.hub_source!r} for {model.name}: where the code comes from is the "
            f"operator's choice ({HUB_DIRS_ENV}={model.name}=/path/to/clone), not a configuration's")
    for key, value in config.hub_kwargs:
        if key not in model.kwargs:
            raise UntrustedHubModelError(f"refusing keyword {key!r} for {model.name}:{model.entry}: allowed: "
                                         f"{', '.join(model.kwargs) or 'none'}")
        if not isinstance(value, (str, int, float, bool)) and value is not None:
            raise UntrustedHubModelError(f"refusing {model.name} keyword {key}={value!r}: only plain values")
    return model


def load_hub_model(config: GlobalConfig):
    """The torch.hub model `config` names (an allow-listed published model), in eval mode on
    `config.device`; its code from the operator's local copy (`hub_dirs()`) or from GitHub."""
    model_spec = published_model(config)
    import torch

    local = hub_dirs().get(model_spec.name)
    if local is not None:
        if not (local / "hubconf.py").is_file():
            raise ConfigError(f"{HUB_DIRS_ENV}: {model_spec.name} -> {local} has no hubconf.py")
        repo, source = str(local), "local"
    else:
        repo, source = model_spec.repo, "github"
    kwargs = dict(config.hub_kwargs)
    try:
        # trust_repo: the repo is the allow-list's (or the operator's own folder), never data's
        model = torch.hub.load(repo, model_spec.entry, source=source, trust_repo=True, verbose=False, **kwargs)
    except ImportError as e:  # the hub repo's own dependencies (e.g. torchvision)
        raise MissingDependencyError(f"torch.hub model {repo}:{model_spec.entry} needs {e.name or e}") from e
    except (OSError, RuntimeError) as e:
        raise FuseLocError(f"cannot load torch.hub model {repo}:{model_spec.entry} (source={source}): {e}") from e
    if not isinstance(model, torch.nn.Module):
        raise FuseLocError(f"{repo}:{model_spec.entry} returned {type(model).__name__}, not a torch module")
    return model.eval().to(config.device)


class HubExtractor(GlobalExtractor):
    """A torch.hub place-recognition model; `dim` is measured on a probe image at load time."""

    def __init__(self, config: GlobalConfig):
        super().__init__(config)
        import torch

        self.model = load_hub_model(config)
        self._mean = torch.tensor(config.mean, device=config.device).view(1, 3, 1, 1)
        self._std = torch.tensor(config.std, device=config.device).view(1, 3, 1, 1)
        probe = np.zeros((64, 64, 3), dtype=np.uint8) if config.resize is None else \
            np.zeros((*config.resize, 3), dtype=np.uint8)
        self.dim = int(self._forward(probe).shape[-1])
        logger.info("torch.hub %s:%s, %d-D", config.hub_repo, config.hub_entry, self.dim)

    def _forward(self, image: np.ndarray) -> np.ndarray:
        import torch

        x = image_to_tensor(image, self.config, self.config.device)
        x = (x - self._mean) / self._std
        with torch.inference_mode():
            out = self.model(x)
        if isinstance(out, (tuple, list)):  # some models return (global, extras)
            out = out[0]
        return out.float().reshape(1, -1)[0].cpu().numpy()

    def extract(self, image: np.ndarray, local: LocalFeatures | None = None) -> np.ndarray:
        return finish(self._forward(check_image(image)), self.dim)
