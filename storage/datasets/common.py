"""What every benchmark adapter shares: check reports, image-name resolution, image sizes,
rescaling a model's cameras to the real images, and writing a prepared dataset.

A prepared dataset is the project's usual folder: `model/` (COLMAP, binary) unless the
download's own model can be referenced as it is, `queries.txt` (hloc query list with
intrinsics), `ground_truth.txt` when the benchmark publishes one, and `dataset.json`.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from ...core.errors import FormatError, FuseLocError, ImageReadError
from ..colmap import write_model
from ..images import image_size
from ..manifest import DatasetManifest, save_manifest
from ..poses import write_poses
from ..queries import QueryEntry, write_query_list

logger = logging.getLogger(__name__)

# Extensions tried when a model names an image by another extension than the file on disk
# (RobotCar's NVM says .png for .jpg files, Cambridge's NVM .jpg for .png files).
IMAGE_EXTENSIONS = (".jpg", ".png", ".jpeg", ".JPG", ".PNG")
_MAX_LISTED = 20  # problems of one kind listed before "... and N more"


class DatasetCheckError(FuseLocError):
    """A download is incomplete or malformed; `problems` lists every finding."""

    def __init__(self, dataset: str, root: Path, problems: list[str]):
        self.dataset, self.root, self.problems = dataset, Path(root), list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{dataset} at {self.root}: {len(self.problems)} problem(s):\n{lines}")


@dataclass
class CheckReport:
    """Findings of a `check_*` function: problems (each a sentence naming the file or folder)
    and counts (images, queries, points...) for the summary; `notes` are informative lines."""

    dataset: str
    root: Path
    problems: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def problem(self, message: str) -> None:
        self.problems.append(message)

    def missing(self, paths: Iterable[Path], what: str) -> None:
        """One problem for a list of missing files (the first _MAX_LISTED named)."""
        paths = list(paths)
        if paths:
            shown = ", ".join(str(p) for p in paths[:_MAX_LISTED])
            more = f" ... and {len(paths) - _MAX_LISTED} more" if len(paths) > _MAX_LISTED else ""
            self.problem(f"{len(paths)} {what} missing: {shown}{more}")

    def require_dir(self, path: Path, what: str) -> bool:
        if path.is_dir():
            return True
        self.problem(f"missing folder {path} ({what})")
        return False

    def require_file(self, path: Path, what: str) -> bool:
        if path.is_file():
            return True
        self.problem(f"missing file {path} ({what})")
        return False

    def attempt(self, fn: Callable, *args, **kwargs):
        """fn(*args, **kwargs), or None with the FuseLocError's message recorded as a problem."""
        try:
            return fn(*args, **kwargs)
        except FuseLocError as e:
            self.problem(str(e))
            return None

    def summary(self) -> str:
        head = f"{self.dataset} at {self.root}: " + ("OK" if self.ok else f"{len(self.problems)} problem(s)")
        lines = [head, *(f"  {k:<28}{v}" for k, v in self.counts.items()), *(f"  note: {n}" for n in self.notes)]
        lines += [f"  - {p}" for p in self.problems]
        return "\n".join(lines)

    def raise_for_problems(self) -> "CheckReport":
        if self.problems:
            raise DatasetCheckError(self.dataset, self.root, self.problems)
        return self


def resolve_image_name(root: Path, name: str) -> str | None:
    """The name (relative to `root`, '/'-separated) of the file `name` refers to: a leading
    './' dropped, and another image extension tried when the named file does not exist. None
    when no such file exists."""
    name = name.replace("\\", "/")
    while name.startswith("./"):
        name = name[2:]
    if (root / name).is_file():
        return name
    stem, dot, _ = name.rpartition(".")
    if dot:
        for ext in IMAGE_EXTENSIONS:
            if (root / (stem + ext)).is_file():
                return stem + ext
    return None


def missing_images(root: Path, names: Iterable[str]) -> list[Path]:
    """Files `root / name` that do not exist."""
    return [root / n for n in names if not (root / n).is_file()]


def read_image_sizes(root: Path, names: Iterable[str]) -> dict[str, tuple[int, int]]:
    """{name: (width, height)} read from the image headers (no decoding). Raises
    ImageReadError naming a missing or unreadable file."""
    names = list(names)
    return {n: image_size(root / n) for n in tqdm(names, desc="image sizes", unit="image", disable=len(names) < 1000)}


def _reprojection_error(rec: pycolmap.Reconstruction, image: pycolmap.Image, camera: pycolmap.Camera,
                        scale: tuple[float, float] = (1.0, 1.0)) -> float:
    """Median reprojection error (px) of an image's triangulated points2D (scaled by `scale`)
    through `camera`; NaN without triangulated points."""
    obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
    if not obs:
        return float("nan")
    xy = np.array([o[0] for o in obs]) * np.asarray(scale)
    pc = np.array([o[1] for o in obs]) @ image.cam_from_world().rotation.matrix().T + image.cam_from_world().translation
    front = pc[:, 2] > 1e-9
    if not front.any():
        return float("inf")
    return float(np.median(np.linalg.norm(camera.img_from_cam(pc[front]) - xy[front], axis=1)))


def rescale_to_images(rec: pycolmap.Reconstruction, images_root: Path, source: Path,
                      size_tolerance: float = 1e-3) -> tuple[pycolmap.Reconstruction, dict[int, float]]:
    """A copy of `rec` whose cameras match the real image sizes under `images_root`.

    Some prepared models (hloc's Cambridge models: 1024 px) were built on downscaled images
    while the images on disk are full size. For each camera, the size of one of its images is
    read; when it differs, the intrinsics are rescaled (COLMAP pixels scale exactly:
    x' = s x). An image's points2D are rescaled too when they are at the model's scale, i.e.
    when they reproject better through the original camera than through the rescaled one
    (models differ: some keep full-size keypoints). Returns (copy, {camera_id: scale}) with
    only the rescaled cameras. Raises FormatError when a camera's images differ in size or the
    scale is not the same on both axes for a single-focal camera model."""
    out = pycolmap.Reconstruction(rec)
    by_camera: dict[int, list[pycolmap.Image]] = {}
    for image in out.images.values():
        by_camera.setdefault(image.camera_id, []).append(image)
    scales: dict[int, float] = {}
    rescaled_points = 0
    for camera_id, images in by_camera.items():
        cam = out.cameras[camera_id]
        try:
            width, height = image_size(images_root / images[0].name)
        except ImageReadError as e:
            raise FormatError(source, None, f"cannot check the size of camera {camera_id}: {e}") from None
        if (width, height) == (cam.width, cam.height):
            continue
        sx, sy = width / cam.width, height / cam.height
        single_focal = len(cam.focal_length_idxs()) == 1
        if single_focal and abs(sx - sy) > size_tolerance * max(sx, sy):
            raise FormatError(source, None, f"camera {camera_id} ({cam.width} x {cam.height}) cannot be rescaled to the "
                              f"image size {width} x {height} of {images[0].name}: scales {sx:.4f} and {sy:.4f} differ")
        original = pycolmap.Camera(cam.todict())
        scaled = pycolmap.Camera(cam.todict())
        scaled.rescale(width, height)
        for image in images:
            if image.num_points3D == 0:
                continue
            if _reprojection_error(out, image, original) < _reprojection_error(out, image, scaled):
                for p in image.points2D:  # in place: pycolmap refuses to replace a non-empty list
                    p.xy = np.asarray(p.xy) * [sx, sy]
                rescaled_points += 1
        out.cameras[camera_id] = scaled
        scales[camera_id] = sx
    if scales:
        logger.info("%s: rescaled %d camera(s) to the image sizes (scale %s); points2D of %d image(s) rescaled too",
                    source, len(scales), ", ".join(f"{s:.4g}" for s in sorted(set(scales.values()))), rescaled_points)
    return out, scales


def write_prepared(out_dir: Path, name: str, images_root: Path, model: pycolmap.Reconstruction | Path,
                   queries: list[QueryEntry], ground_truth: Mapping[str, pycolmap.Rigid3d] | None = None) -> Path:
    """Write a prepared dataset folder (see module doc); `model` is written to `out_dir/model`
    when it is a Reconstruction, referenced when it is a folder. Returns the manifest path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model_dir = write_model(model, out_dir / "model") if isinstance(model, pycolmap.Reconstruction) else Path(model)
    manifest = DatasetManifest(
        name=name,
        images=Path(images_root).resolve(),
        model=model_dir.resolve(),
        queries=write_query_list(queries, out_dir / "queries.txt").resolve() if queries else None,
        ground_truth=write_poses(ground_truth, out_dir / "ground_truth.txt").resolve() if ground_truth else None,
    )
    path = save_manifest(manifest, out_dir / "dataset.json")
    logger.info("prepared %s: %s (%d queries%s)", name, path, len(queries),
                f", {len(ground_truth)} ground-truth poses" if ground_truth else "")
    return path
