"""Learned local features from kornia 0.9 (pure torch) with the weights shipped in wheels.

Pixel conventions (checked in kornia 0.9.2's sources and docstrings): ALIKED (sub-pixel soft-argmax,
`wh * (k + 1) / 2` with `wh = (W - 1, H - 1)`), DISK (integer heat-map maxima) and XFeat
(`(i + 0.5) * W / W' - 0.5` after its internal resize to multiples of 32) all put pixel centres
on integer coordinates, the convention of `kornia.feature.laf_from_center_scale_ori`. COLMAP puts
the top-left pixel's centre at (0.5, 0.5), so every model's keypoints get +0.5 before they are
scaled back to the original image.
"""
from __future__ import annotations

import logging
from collections import defaultdict

import numpy as np
import torch

from ...core.features import FeatureConfig, LocalFeatures
from ...core.shapes import check_shape
from .base import LocalFeatureExtractor
from .registry import feature_spec
from .resize import resize_max_side, to_original_pixels
from .weights import load_checkpoint, load_into, resolve_weights

logger = logging.getLogger(__name__)

# kornia's convention (pixel centres on integers) -> COLMAP's (centres at +0.5)
KORNIA_TO_COLMAP = 0.5


class KorniaExtractor(LocalFeatureExtractor):
    """Shared plumbing: load weights once, resize, batch images of equal size, map keypoints back.

    Subclasses build the network in `_build(weights_path)` and run it in `_detect(images)`,
    `images` `[B x 3 x H x W]` float32 in [0, 1] -> per image (keypoints `[N x 2]` in kornia's
    convention, scores `[N]`, descriptors `[N x D]`) of the resized image.
    """

    #: images of one size run through the network together, at most this many at a time
    batch_size = 4
    #: checkpoint sub-dictionary that holds the weights, if any
    checkpoint_key: str | None = None

    def __init__(self, config: FeatureConfig):
        super().__init__(config)
        spec = feature_spec(config.name)
        self.dim = spec.dim
        self.device = torch.device(config.device)
        path = resolve_weights(config.weights, spec.weights, f"local feature {config.name}")
        self.model = self._build(path).to(self.device).eval()
        logger.info("loaded %s weights from %s", config.name, path)

    def _build(self, weights_path) -> torch.nn.Module:
        raise NotImplementedError

    def _detect(self, images: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        raise NotImplementedError

    def extract(self, image: np.ndarray) -> LocalFeatures:
        return self.extract_batch([image])[0]

    @torch.no_grad()
    def extract_batch(self, images: list[np.ndarray]) -> list[LocalFeatures]:
        prepared = []
        groups: dict[tuple, list[int]] = defaultdict(list)
        for i, image in enumerate(images):
            check_shape(f"image {i}", image, (None, None, 3))
            small, scale_xy = resize_max_side(image, self.config.resize_max)
            prepared.append((small, scale_xy, (image.shape[1], image.shape[0])))
            groups[small.shape].append(i)

        results: list[LocalFeatures | None] = [None] * len(images)
        for indices in groups.values():
            for start in range(0, len(indices), self.batch_size):
                chunk = indices[start : start + self.batch_size]
                # np.stack copies: read_image's arrays can be read-only, which torch warns about
                batch = torch.from_numpy(np.stack([prepared[i][0] for i in chunk]))
                batch = batch.permute(0, 3, 1, 2).to(self.device, torch.float32) / 255.0
                for i, (kp, scores, desc) in zip(chunk, self._detect(batch)):
                    results[i] = self._finish(kp, scores, desc, *prepared[i][1:])
        return results

    def _finish(self, kp, scores, desc, scale_xy, image_size) -> LocalFeatures:
        kp = kp.float().cpu().numpy().reshape(-1, 2)
        scores = scores.float().cpu().numpy().reshape(-1)
        desc = desc.float().cpu().numpy().reshape(len(kp), -1)
        # Highest score first, ties in the model's own order: a fixed order for a given image.
        order = np.argsort(-scores, kind="stable")[: self.config.max_keypoints]
        desc = desc[order]
        # Models L2-normalise already; renormalising is cheap and guards reduced-precision runs.
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return LocalFeatures(
            keypoints=to_original_pixels(kp[order] + KORNIA_TO_COLMAP, scale_xy),
            descriptors=np.ascontiguousarray(desc, dtype=np.float32),
            scores=np.ascontiguousarray(scores[order], dtype=np.float32),
            image_size=image_size,
            meta={"feature": self.config.name},
        )


class AlikedExtractor(KorniaExtractor):
    """ALIKED (`aliked-n16`, `aliked-n32`, `aliked-t16`), sub-pixel keypoints.

    Without `detection_threshold` it keeps the `max_keypoints` strongest score-map maxima (top-k
    mode); with one, the maxima above it, at most `max_keypoints`.
    """

    def _build(self, weights_path):
        from kornia.feature import ALIKED

        threshold = self.config.detection_threshold
        model = ALIKED(
            model_name=self.config.name,
            max_num_keypoints=self.config.max_keypoints,
            # kornia picks top-k mode for a non-positive threshold
            detection_threshold=threshold if threshold is not None else 0.0,
        )
        load_into(model, load_checkpoint(weights_path), weights_path, strict=True)
        return model

    def _detect(self, images):
        return [(f.keypoints, f.keypoint_scores, f.descriptors) for f in self.model(images)]


class DiskExtractor(KorniaExtractor):
    """DISK (depth checkpoint), integer-pixel keypoints of the resized image; 5 x 5 NMS."""

    batch_size = 2  # the U-Net keeps full-resolution maps: memory grows fast with the batch

    def _build(self, weights_path):
        from kornia.feature import DISK

        model = DISK()
        load_into(model, load_checkpoint(weights_path, key="extractor"), weights_path, strict=True)
        return model

    def _detect(self, images):
        threshold = self.config.detection_threshold
        features = self.model(
            images,
            n=self.config.max_keypoints,
            score_threshold=threshold if threshold is not None else 0.0,
            pad_if_not_divisible=True,
        )
        return [(f.keypoints, f.detection_scores, f.descriptors) for f in features]


class XFeatExtractor(KorniaExtractor):
    """XFeat sparse keypoints (`detectAndCompute`), 64-D descriptors."""

    def _build(self, weights_path):
        from kornia.feature import XFeat

        threshold = self.config.detection_threshold
        model = XFeat(top_k=self.config.max_keypoints, detection_threshold=threshold if threshold is not None else 0.05)
        load_into(model.net, load_checkpoint(weights_path), weights_path, strict=True)
        return model

    def _detect(self, images):
        return [(f["keypoints"], f["scores"], f["descriptors"]) for f in self.model.detectAndCompute(images)]
