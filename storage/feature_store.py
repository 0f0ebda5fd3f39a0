"""A folder of local features, one `.npz` per image, written atomically.

Layout: `root/<image name>.npz` (image names may contain slashes: subfolders mirror them), each
holding `keypoints` `[N x 2]` float32, `descriptors` `[N x D]` float32, `scores` `[N]` float32,
`image_size` `[2]` int64 (width, height) and `feature` (the extractor's name, a unicode scalar).
Files are read with `allow_pickle=False`, so a file can carry data only, never code. Each file
is written to a temporary name in the same folder and moved into place with `os.replace`, so a
killed run leaves complete files or none: presence means complete, which is what lets
`extract_features` resume. The folder name records provenance (`FeatureConfig.tag`).
Only these arrays are kept: extra `LocalFeatures.meta` entries (SIFT's scales and orientations)
are not stored.
"""
from __future__ import annotations

import zipfile
from pathlib import Path, PurePosixPath

import numpy as np

from ..core.errors import FormatError, FuseLocError
from ..core.features import LocalFeatures
from .atomic import atomic_open

SUFFIX = ".npz"
_KEYS = ("keypoints", "descriptors", "scores", "image_size")


class InvalidImageNameError(FuseLocError, ValueError):
    """An image name that would escape the store (absolute, `..`, empty)."""


class MissingFeaturesError(FuseLocError, KeyError):
    """The store has no features for this image."""

    def __str__(self) -> str:
        return self.args[0]


def _check_name(name: str) -> PurePosixPath:
    path = PurePosixPath(name)
    if not name or path.is_absolute() or "\\" in name or any(p in ("", ".", "..") for p in name.split("/")):
        raise InvalidImageNameError(f"invalid image name {name!r}: use a relative path without '.' or '..'")
    return path


class FeatureStore:
    """`store.put(name, features)`, `store.get(name) -> LocalFeatures`, `name in store`, `store.names()`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, name: str) -> Path:
        return self.root / (str(_check_name(name)) + SUFFIX)

    def __contains__(self, name: str) -> bool:
        return self.path(name).is_file()

    def __len__(self) -> int:
        return len(self.names())

    def names(self) -> list[str]:
        """Stored image names, sorted (temporary files of interrupted writes are not listed)."""
        if not self.root.is_dir():
            return []
        return sorted(p.relative_to(self.root).as_posix()[: -len(SUFFIX)] for p in self.root.rglob("*" + SUFFIX))

    def put(self, name: str, features: LocalFeatures) -> Path:
        """Write one image's features atomically; replaces an existing entry."""
        path = self.path(name)
        arrays = {
            "keypoints": np.asarray(features.keypoints, dtype=np.float32),
            "descriptors": np.asarray(features.descriptors, dtype=np.float32),
            "scores": np.asarray(features.scores, dtype=np.float32),
            "image_size": np.asarray(features.image_size, dtype=np.int64),
            "feature": np.asarray(str(features.meta.get("feature", ""))),
        }
        # The temporary name does not end in .npz, so names() never lists a half-written file.
        with atomic_open(path, "wb") as f:
            np.savez(f, **arrays)
        return path

    def get(self, name: str) -> LocalFeatures:
        path = self.path(name)
        if not path.is_file():
            raise MissingFeaturesError(f"no features for image {name!r} in {self.root}")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in _KEYS if k not in data.files]
                if missing:
                    raise FormatError(path, None, f"missing arrays {missing}")
                arrays = {k: data[k] for k in _KEYS}
                feature = str(data["feature"]) if "feature" in data.files else ""
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
            if isinstance(e, FuseLocError):
                raise
            raise FormatError(path, None, f"unreadable feature file ({type(e).__name__}: {e})") from None
        size = arrays["image_size"]
        if size.shape != (2,):
            raise FormatError(path, None, f"image_size must hold (width, height), got shape {list(size.shape)}")
        try:
            return LocalFeatures(
                keypoints=arrays["keypoints"],
                descriptors=arrays["descriptors"],
                scores=arrays["scores"],
                image_size=(int(size[0]), int(size[1])),
                meta={"feature": feature} if feature else {},
            )
        except FuseLocError as e:  # ShapeError: arrays of inconsistent lengths
            raise FormatError(path, None, str(e)) from None
