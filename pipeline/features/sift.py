"""SIFT from pycolmap (`FeatureExtractor.create`, CPU), in FuseLoc's LocalFeatures form."""
from __future__ import annotations

import logging

import numpy as np
from PIL import Image

from ...core.features import FeatureConfig, LocalFeatures
from ...core.shapes import check_shape
from .base import LocalFeatureExtractor
from .resize import to_original_pixels

logger = logging.getLogger(__name__)


def sift_descriptors_to_float(descriptors: np.ndarray) -> np.ndarray:
    """pycolmap's uint8 descriptors `[N x 128]` (L2 norm ~512) -> float32, unit L2 norm."""
    d = descriptors.astype(np.float32)
    norms = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(norms, 1e-12)


class SiftExtractor(LocalFeatureExtractor):
    """DoG keypoints + SIFT descriptors (pycolmap 4.x).

    `sift`: COLMAP's default L1_ROOT normalisation, i.e. RootSIFT (Arandjelovic & Zisserman);
    `sift-l2`: classic L2-normalised SIFT. COLMAP's keypoints already use the (0.5, 0.5)
    pixel-centre convention. SIFT has no detection score: `scores` is the keypoint scale (COLMAP
    too keeps the coarsest-scale features when it trims), so large, stable blobs come first.
    Duplicate orientations can push the count over `max_num_features`; the result is cut to
    `max_keypoints`. Extra per-keypoint data: `meta["scales"]`, `meta["orientations"]` `[N]`
    (original-image pixels, radians).
    """

    dim = 128

    def __init__(self, config: FeatureConfig):
        super().__init__(config)
        import pycolmap

        self._pycolmap = pycolmap
        options = pycolmap.FeatureExtractionOptions()
        options.sift.max_num_features = config.max_keypoints
        if config.detection_threshold is not None:
            options.sift.peak_threshold = config.detection_threshold
        options.sift.normalization = (
            pycolmap.Normalization.L2 if config.name == "sift-l2" else pycolmap.Normalization.L1_ROOT
        )
        device = pycolmap.Device.cuda if config.device.startswith("cuda") else pycolmap.Device.cpu
        self._extractor = pycolmap.FeatureExtractor.create(options, device)

    def extract(self, image: np.ndarray) -> LocalFeatures:
        check_shape("image", image, (None, None, 3))
        h, w = image.shape[:2]
        small, scale_xy = self.resize(image)
        gray = np.ascontiguousarray(np.asarray(Image.fromarray(small).convert("L")))
        keypoints, descriptors = self._extractor.extract_from_uint8_array(gray)
        kp = self._pycolmap.keypoints_to_matrix(keypoints).reshape(-1, 4)
        desc = np.asarray(descriptors.data).reshape(len(kp), self.dim)

        # Largest scale first; a stable sort keeps COLMAP's order among equal scales (deterministic).
        order = np.argsort(-kp[:, 2], kind="stable")[: self.config.max_keypoints]
        kp, desc = kp[order], desc[order]
        mean_scale = float(np.sqrt(scale_xy[0] * scale_xy[1]))
        return LocalFeatures(
            keypoints=to_original_pixels(kp[:, :2], scale_xy),
            descriptors=sift_descriptors_to_float(desc),
            scores=(kp[:, 2] * mean_scale).astype(np.float32),
            image_size=(w, h),
            meta={
                "feature": self.config.name,
                "scales": (kp[:, 2] * mean_scale).astype(np.float32),
                "orientations": kp[:, 3].astype(np.float32),
            },
        )
