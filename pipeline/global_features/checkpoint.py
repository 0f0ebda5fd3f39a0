"""NetVLAD (Arandjelovic et al. 2016) in torch, loaded from a user's state-dict checkpoint.

Architecture: the ALIKED trunk (blocks 1-4 of kornia's ALIKED, `config.backbone`), then a
NetVLAD layer with `config.num_clusters` clusters: L2-normalised local features, soft
assignment by a 1x1 convolution, residual aggregation, intra- and global L2 normalisation.
Output `[K x C]`. No published weights exist for this exact model; the adapter exists so that a
model trained elsewhere can be deployed, and the loader is strict: every key and shape must
match, otherwise a FormatError lists the differences.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ...core.errors import FormatError, FuseLocError, MissingDependencyError
from ...core.features import LocalFeatures
from ..features.weights import load_checkpoint as load_weights_file
from .backbones import image_to_tensor
from .base import GlobalConfig, GlobalExtractor, check_image, finish

logger = logging.getLogger(__name__)


def _torch_modules():
    """Module classes defined lazily: `pipeline.global_features` must import without torch."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    class AlikedTrunk(nn.Module):
        """ALIKED's blocks 1-4 (`[B x 3 x H x W]` in [0, 1] -> `[B x C x H/32 x W/32]`, or block 3)."""

        def __init__(self, model_name: str = "aliked-n16", layer: str = "block4"):
            super().__init__()
            from kornia.feature import ALIKED

            if layer not in ("block3", "block4"):
                raise FuseLocError(f"netvlad: layer must be block3 or block4, got {layer!r}")
            a = ALIKED(model_name=model_name)
            self.layer = layer
            self.block1, self.block2, self.block3 = a.block1, a.block2, a.block3
            self.block4 = a.block4 if layer == "block4" else None
            self.pool2, self.pool4 = a.pool2, a.pool4
            self.channels = (a.block3 if layer == "block3" else a.block4).downsample.out_channels

        def forward(self, x):
            h, w = (x.shape[-2] // 32) * 32, (x.shape[-1] // 32) * 32
            x = self.block3(self.pool4(self.block2(self.pool2(self.block1(x[..., :h, :w])))))
            return x if self.block4 is None else self.block4(self.pool4(x))

    class NetVLAD(nn.Module):
        """`[B x C x h x w]` -> `[B x K*C]`, normalised as in the NetVLAD paper."""

        def __init__(self, num_clusters: int, dim: int):
            super().__init__()
            self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
            self.centroids = nn.Parameter(torch.rand(num_clusters, dim))

        def forward(self, x):
            x = F.normalize(x, dim=1)
            soft = F.softmax(self.conv(x).flatten(2), dim=1)  # [B x K x N]
            feats = x.flatten(2)  # [B x C x N]
            # sum_n a_kn (x_n - c_k) = (A X^T)_k - (sum_n a_kn) c_k
            v = soft @ feats.transpose(1, 2) - soft.sum(-1, keepdim=True) * self.centroids[None]
            v = F.normalize(v, dim=2)
            return F.normalize(v.flatten(1), dim=1)

    class NetVLADNet(nn.Module):
        def __init__(self, model_name: str, layer: str, num_clusters: int):
            super().__init__()
            self.backbone = AlikedTrunk(model_name, layer)
            self.pool = NetVLAD(num_clusters, self.backbone.channels)

        def forward(self, x):
            return self.pool(self.backbone(x))

    return NetVLADNet


def build_netvlad(config: GlobalConfig):
    """The (randomly initialised) torch module of `config`: `[B x 3 x H x W]` -> `[B x K*C]`."""
    return _torch_modules()(config.backbone, config.layer, config.num_clusters)


def _unwrap(obj, path: Path) -> dict:
    """A state dict as users save them: plain, under "state_dict"/"model_state_dict" (Lightning,
    common training scripts), with or without DataParallel's "module." prefix."""
    for key in ("state_dict", "model_state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise FormatError(path, None, f"expected a state dict, got {type(obj).__name__}")
    if obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return obj


def load_checkpoint(model, path: str | Path) -> None:
    """Load `path` into `model` strictly (`torch.load(weights_only=True)`).

    Raises FormatError naming the missing keys, unexpected keys and shape mismatches.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingDependencyError(f"netvlad: weights file {path} does not exist")
    state = _unwrap(load_weights_file(path), path)
    want = model.state_dict()
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    shapes = sorted(f"{k} {list(state[k].shape)} != {list(want[k].shape)}"
                    for k in set(want) & set(state) if tuple(state[k].shape) != tuple(want[k].shape))
    if missing or unexpected or shapes:
        def few(xs):
            return ", ".join(xs[:5]) + (f" (+{len(xs) - 5} more)" if len(xs) > 5 else "")
        parts = [f"missing keys: {few(missing)}" if missing else "",
                 f"unexpected keys: {few(unexpected)}" if unexpected else "",
                 f"shape mismatches: {few(shapes)}" if shapes else ""]
        raise FormatError(path, None, "state dict does not match the netvlad model "
                          f"({model.__class__.__name__}); " + "; ".join(p for p in parts if p))
    model.load_state_dict(state, strict=True)


class NetVLADCheckpointExtractor(GlobalExtractor):
    """NetVLAD on the ALIKED trunk from `config.weights`; `[num_clusters * C]`."""

    def __init__(self, config: GlobalConfig):
        super().__init__(config)
        if not config.weights:
            raise FuseLocError("netvlad needs weights= a state-dict file (no published weights ship for it)")
        self.model = build_netvlad(config)
        load_checkpoint(self.model, config.weights)
        self.model = self.model.eval().to(config.device)
        self.dim = config.num_clusters * self.model.backbone.channels
        logger.info("netvlad %s from %s, %d-D", config.backbone, config.weights, self.dim)

    def extract(self, image: np.ndarray, local: LocalFeatures | None = None) -> np.ndarray:
        import torch

        x = image_to_tensor(check_image(image), self.config, self.config.device)
        with torch.inference_mode():
            return finish(self.model(x)[0].cpu().numpy(), self.dim)
