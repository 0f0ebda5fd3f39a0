"""Published place-recognition models loaded the way their authors publish them: torch.hub.

`torch.hub.load(config.hub_repo, config.hub_entry, source=config.hub_source, **hub_kwargs)`
returns a module mapping a normalised `[B x 3 x H x W]` image batch to `[B x G]`. The presets
(`megaloc`, `eigenplaces`, `salad` in registry.py) carry each model's documented input size and
ImageNet normalisation. With source="github" torch.hub downloads the code and weights into its
cache on first use (`TORCH_HOME`); pre-fetch them on a machine with network access. A local
clone works with source="local" and `hub_repo` set to its directory.
"""
from __future__ import annotations

import logging

import numpy as np

from ...core.errors import FuseLocError, MissingDependencyError
from ...core.features import LocalFeatures
from .backbones import image_to_tensor
from .base import GlobalConfig, GlobalExtractor, check_image, finish

logger = logging.getLogger(__name__)


def load_hub_model(config: GlobalConfig):
    """The torch.hub model of `config`, in eval mode on `config.device`."""
    import torch

    if not config.hub_repo or not config.hub_entry:
        raise FuseLocError("hub global descriptor: set hub_repo and hub_entry (or use a preset: megaloc, eigenplaces, salad)")
    if config.hub_source not in ("github", "local"):
        raise FuseLocError(f"hub_source must be 'github' or 'local', got {config.hub_source!r}")
    try:
        model = torch.hub.load(config.hub_repo, config.hub_entry, source=config.hub_source,
                               trust_repo=True, verbose=False, **dict(config.hub_kwargs))
    except ImportError as e:  # the hub repo's own dependencies (e.g. torchvision)
        raise MissingDependencyError(f"torch.hub model {config.hub_repo}:{config.hub_entry} needs {e.name or e}") from e
    except (OSError, RuntimeError) as e:
        raise FuseLocError(f"cannot load torch.hub model {config.hub_repo}:{config.hub_entry} "
                           f"(source={config.hub_source}): {e}") from e
    if not isinstance(model, torch.nn.Module):
        raise FuseLocError(f"{config.hub_repo}:{config.hub_entry} returned {type(model).__name__}, not a torch module")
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
