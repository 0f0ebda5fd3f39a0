"""COLMAP reconstructions (cameras / images / points3D, binary or text) via pycolmap.

pycolmap 4.x also writes rigs and frames; models from COLMAP 3.x without them still read (pycolmap
then creates trivial rigs and frames). A map built from known poses must give every camera a
trivial rig and every image a trivial frame, or pycolmap refuses to write or use it:
`add_posed_image` is the one place that does this.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import FormatError, FuseLocError

logger = logging.getLogger(__name__)

REQUIRED_FILES = ("cameras", "images", "points3D")
OPTIONAL_FILES = ("rigs", "frames")  # pycolmap >= 3.12 / 4.x


class ModelError(FuseLocError, ValueError):
    """A reconstruction cannot take the requested change (e.g. an image name already present)."""


def detect_model_format(path: str | Path) -> str:
    """'bin' or 'txt' for a COLMAP model folder (binary wins when both are complete, as in
    COLMAP). Raises FormatError naming the folder and the missing files."""
    path = Path(path)
    if not path.is_dir():
        raise FormatError(path, None, "COLMAP model: no such folder")
    for ext in ("bin", "txt"):
        if all((path / f"{name}.{ext}").is_file() for name in REQUIRED_FILES):
            return ext
    present = {ext: [n for n in REQUIRED_FILES if (path / f"{n}.{ext}").is_file()] for ext in ("bin", "txt")}
    ext = "bin" if len(present["bin"]) >= len(present["txt"]) else "txt"
    missing = [f"{n}.{ext}" for n in REQUIRED_FILES if n not in present[ext]]
    raise FormatError(path, None, f"COLMAP model: missing {', '.join(missing)} (needs cameras, images and points3D as .bin or .txt)")


def read_model(path: str | Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (format auto-detected). Raises FormatError naming the folder
    and the missing files, or the files pycolmap could not parse."""
    path = Path(path)
    ext = detect_model_format(path)
    rec = pycolmap.Reconstruction()
    try:
        (rec.read_binary if ext == "bin" else rec.read_text)(str(path))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with a C++ check message
        files = [f"{n}.{ext}" for n in REQUIRED_FILES + OPTIONAL_FILES if (path / f"{n}.{ext}").is_file()]
        detail = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise FormatError(path, None, f"corrupt COLMAP {ext} model ({', '.join(files)}): {detail}") from None
    logger.debug("read COLMAP model %s: %d images, %d points", path, rec.num_images(), rec.num_points3D())
    return rec


def write_model(rec: pycolmap.Reconstruction, path: str | Path, text: bool = False) -> Path:
    """Write a reconstruction to a folder (binary unless `text`), creating it. Model files of
    the other format in that folder are removed, because readers prefer binary and would
    otherwise pick up a stale model. Returns the folder."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    ext, other = ("txt", "bin") if text else ("bin", "txt")
    for name in REQUIRED_FILES + OPTIONAL_FILES:
        stale = path / f"{name}.{other}"
        if stale.is_file():
            logger.info("removing stale %s (writing a %s model)", stale, ext)
            stale.unlink()
    (rec.write_text if text else rec.write_binary)(str(path))
    return path


def model_stats(rec: pycolmap.Reconstruction) -> dict:
    """Summary numbers for logs and CLI prints: cameras, images, registered_images, points,
    observations, mean_track_length, mean_reprojection_error_px (NaN without points). The
    error is recomputed from the current poses on a copy, since stored point errors may be
    stale or unset (-1)."""
    num_points = rec.num_points3D()
    error = math.nan
    if num_points:
        copy = pycolmap.Reconstruction(rec)
        copy.update_point_3d_errors()
        error = float(copy.compute_mean_reprojection_error())
    return {
        "cameras": rec.num_cameras(),
        "images": rec.num_images(),
        "registered_images": rec.num_reg_images(),
        "points": num_points,
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if num_points else 0.0,
        "mean_reprojection_error_px": error,
    }


def _same_camera(a: pycolmap.Camera, b: pycolmap.Camera) -> bool:
    return (a.model == b.model and a.width == b.width and a.height == b.height
            and np.array_equal(np.asarray(a.params), np.asarray(b.params)))


def add_posed_image(rec: pycolmap.Reconstruction, name: str, camera: pycolmap.Camera,
                    cam_from_world: pycolmap.Rigid3d, keypoints: np.ndarray | None = None) -> int:
    """Add a registered image with a known pose; returns its image_id.

    The camera is reused when the reconstruction already has an identical one (model, size,
    params), else added with a trivial rig. `keypoints` `[N x 2]` (COLMAP pixel convention)
    become the image's points2D, for triangulating or attaching observations later. Raises
    ModelError when `name` is already in the reconstruction."""
    if rec.find_image_with_name(name) is not None:
        raise ModelError(f"image {name!r} is already in the reconstruction")
    camera_id = next((cid for cid, cam in rec.cameras.items() if _same_camera(cam, camera)), None)
    if camera_id is None:
        camera_id = max([*rec.cameras, *rec.rigs], default=0) + 1  # trivial rig_id == camera_id
        new = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                              params=camera.params, camera_id=camera_id)
        rec.add_camera_with_trivial_rig(new)
    image_id = max([*rec.images, *rec.frames], default=0) + 1  # trivial frame_id == image_id
    points = np.zeros((0, 2)) if keypoints is None else np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    image = pycolmap.Image(name=name, keypoints=points, camera_id=camera_id, image_id=image_id)
    rec.add_image_with_trivial_frame(image, cam_from_world)
    return image_id
