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
from .budget import batch_size, plan_tiles
from .registry import feature_spec
from .resize import to_original_pixels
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

    #: images of one size run through the network together, at most this many at a time (fewer
    #: where the memory budget says so)
    batch_size = 4
    #: checkpoint sub-dictionary that holds the weights, if any
    checkpoint_key: str | None = None
    #: how the network pads an image to its stride (tiles are cut from the image padded the
    #: same way), and the pixels from the image's edge it never detects in
    pad_multiple, pad_centred, pad_mode, edge = 32, True, "replicate", 2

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
        """Images of one resized size run together, as many as the memory budget holds (at most
        `batch_size`); an image that alone exceeds it runs in tiles (or capped, see `resize`)."""
        prepared = []
        groups: dict[tuple, list[int]] = defaultdict(list)
        for i, image in enumerate(images):
            check_shape(f"image {i}", image, (None, None, 3))
            small, scale_xy = self.resize(image)
            prepared.append((small, scale_xy, (image.shape[1], image.shape[0])))
            groups[small.shape].append(i)

        results: list[LocalFeatures | None] = [None] * len(images)
        for (h, w, _), indices in groups.items():
            step = batch_size(self.memory, self.config.memory_budget_mb, h, w, most=self.batch_size)
            if step == 0:  # one image alone exceeds the budget
                for i in indices:
                    results[i] = self._finish(*self._detect_tiled(prepared[i][0]), *prepared[i][1:])
                continue
            for start in range(0, len(indices), step):
                chunk = indices[start : start + step]
                for i, (kp, scores, desc) in zip(chunk, self._detect(self._tensor([prepared[i][0] for i in chunk]))):
                    results[i] = self._finish(kp, scores, desc, *prepared[i][1:])
        return results

    def _tensor(self, images: list[np.ndarray]) -> torch.Tensor:
        """`[B x 3 x H x W]` float32 in [0, 1] on the device from uint8 `[H x W x 3]` images."""
        # np.stack copies: read_image's arrays can be read-only, which torch warns about
        batch = torch.from_numpy(np.stack(images))
        return batch.permute(0, 3, 1, 2).to(self.device, torch.float32) / 255.0

    def _padding(self, height: int, width: int) -> tuple[int, int, int, int]:
        """(left, right, top, bottom) pixels the network pads a `height x width` image with to
        reach a multiple of its stride (`pad_multiple`), placed as the network places them."""
        m = self.pad_multiple
        ph, pw = -height % m, -width % m
        if self.pad_centred:
            return pw // 2, pw - pw // 2, ph // 2, ph - ph // 2
        return 0, pw, 0, ph

    def _detect_tiled(self, image: np.ndarray):
        """(keypoints `[N x 2]`, scores `[N]`, descriptors `[N x D]`) of `image` `[H x W x 3]` from
        overlapping crops of the image padded as the network pads it (so every crop sees the
        whole image's pooling grid and border), each crop's detections inside its core.

        Per crop the network keeps its `max_keypoints` best; the best `max_keypoints` of the whole
        image inside a core are among them, so `_finish`'s cut of the union is the untiled top-k
        wherever a crop's maps equal the whole image's (away from the crop's edge: the margin).
        """
        h, w = image.shape[:2]
        left, right, top, bottom = self._padding(h, w)
        padded = torch.nn.functional.pad(self._tensor([image]), (left, right, top, bottom), mode=self.pad_mode)
        tiles = plan_tiles(self.memory, self.config.memory_budget_mb, h + top + bottom, w + left + right)
        logger.debug("%s: %d x %d image in %d tiles", self.config.name, w, h, len(tiles))
        e = self.edge
        kps, scores, descs = [], [], []
        for t in tiles:
            kp, sc, desc = self._detect(padded[:, :, t.y0 : t.y1, t.x0 : t.x1].contiguous())[0]
            kp = kp.float().reshape(-1, 2) + torch.tensor([t.x0, t.y0], dtype=torch.float32, device=kp.device)
            px = torch.floor(kp + 0.5)  # the pixel a keypoint lies in (kornia: centres on integers)
            keep = (px[:, 0] >= t.cx0) & (px[:, 0] < t.cx1) & (px[:, 1] >= t.cy0) & (px[:, 1] < t.cy1)
            px -= torch.tensor([left, top], dtype=torch.float32, device=kp.device)
            # where the whole-image call detects: not in the padding, nor `edge` pixels from the border
            keep &= (px[:, 0] >= e) & (px[:, 0] < w - e) & (px[:, 1] >= e) & (px[:, 1] < h - e)
            kps.append(kp[keep] - torch.tensor([left, top], dtype=torch.float32, device=kp.device))
            scores.append(sc.reshape(-1)[keep])
            descs.append(desc.reshape(len(keep), desc.shape[-1])[keep])
        return torch.cat(kps), torch.cat(scores), torch.cat(descs)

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
    # zero padding at the bottom and right to a multiple of 16; the 5 x 5 NMS window never
    # detects within 2 px of the edge
    pad_multiple, pad_centred, pad_mode, edge = 16, False, "constant", 2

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
