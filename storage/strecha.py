"""Strecha multi-view sets (fountain-P11, entry-P10, Herz-Jesus-P25, ...) as FuseLoc datasets.

Layout of one scene folder: `images/NNNN.jpg`, `images/K.txt`, and `gt_dense_cameras/NNNN.jpg.camera`,
9 lines: K (3 lines), distortion `0 0 0`, R camera-to-world (3 lines), the centre C, `width height`.
A world point X projects to x ~ K R^T (X - C), so cam_from_world = (R^T, -R^T C). The rotations
are orthonormal only to ~1e-6, so they go through `core.geometry.rigid` (projection to SO(3)).

Pixel convention (decided here, used by every Strecha import): COLMAP puts the centre of the
top-left pixel at (0.5, 0.5); we take the Strecha K to put it at (0, 0), so the COLMAP cameras
written here have cx = K[0, 2] + 0.5 and cy = K[1, 2] + 0.5 (`PIXEL_OFFSET`; `pixel_offset=0.0`
imports K unchanged). Why:
- The image centre cannot decide it: the principal point (1520.69, 1006.81) is ~16 px from the
  centre of the 3072 x 2048 images under either convention.
- One K serves all three scenes, i.e. it comes from one lab calibration; the calibration tools of
  the time (Bouguet's toolbox, OpenCV) report K with the top-left pixel centre at (0, 0), and so
  does openMVG, which redistributes the files and reads K unchanged with integer pixel centres.
- The data do not contradict it, but cannot prove it either. Measured: pycolmap SIFT keypoints
  (COLMAP convention, full resolution; mutual nearest neighbours, ratio 0.8) scored by their
  Sampson distance to the ground-truth epipolar geometry (matches < 2 px, all image pairs) while
  a common offset d was added to the principal point. Best d: entry-P10 (+0.4, +0.5) px (all 10
  images, 48k matches; mean squared Sampson error 0.263 at d=0 vs 0.259 at d=+0.5),
  Herz-Jesus-P25 (+0.4, +0.5) (images 0,2,3,5; 3.9k matches), but fountain-P11 (+0.1, -0.2)
  (all 11 images, 57k matches; 0.226 at d=0 vs 0.232 at d=+0.5). fountain-P11 and entry-P10
  share the camera and its K, so their disagreement is ground-truth pose noise (a 0.5 px common
  shift moves the residual by only ~2 %: near-rectified pairs cannot see it), not a convention.
Either way the choice moves pixels by 0.5 px at most, the order of the ground truth's own pose
noise measured above (median epipolar residual of correct matches: ~0.2 px).

Query split (project convention, data README): in each scene, images whose index i satisfies
i % 3 == 1 are queries, the rest form the map. Images are not copied: the manifest's images
root is the folder holding the scene folders and names are `SCENE/images/NNNN.jpg`, so several
scenes can share one map. fountain-P11 and entry-P10 share one world frame and stay in it;
other sites are moved far away (+1000 m on x per extra site) so no two sites overlap by accident,
and the offsets are recorded in the manifest (`world_offsets`, added to the scene's frame).
"""
from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import ConfigError, FormatError
from ..core.geometry import project_to_so3, rigid
from .colmap import add_posed_image, write_model
from .manifest import DatasetManifest, save_manifest
from .poses import write_poses
from .queries import QueryEntry, write_query_list
from .text import parse_floats, parse_positive_int, read_lines

logger = logging.getLogger(__name__)

PIXEL_OFFSET = 0.5  # COLMAP pixel = Strecha pixel + 0.5 (see the module docstring)
SITE_SPACING_M = 1000.0
# Scenes whose ground truth shares one world frame (stated by the data's README); every other
# scene is its own site. Extend only with verified facts.
STRECHA_SITES = {"fountain-P11": "fountain-entry", "entry-P10": "fountain-entry"}
_ROTATION_TOLERANCE = 1e-4  # the files are orthonormal to ~1e-6; 1e-4 still catches a wrong matrix


@dataclass(frozen=True)
class StrechaCamera:
    """One `.camera` file: K `[3 x 3]`, R camera-to-world `[3 x 3]`, centre C `[3]` (metres),
    image size. Pixel coordinates of K are Strecha's (top-left pixel centre at (0, 0))."""

    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    width: int
    height: int

    def colmap_camera(self, pixel_offset: float = PIXEL_OFFSET) -> pycolmap.Camera:
        """PINHOLE camera in COLMAP's pixel convention."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        return pycolmap.Camera(model="PINHOLE", width=self.width, height=self.height,
                               params=[fx, fy, cx + pixel_offset, cy + pixel_offset])

    def cam_from_world(self, world_offset: Sequence[float] = (0.0, 0.0, 0.0)) -> pycolmap.Rigid3d:
        """(R^T, -R^T (C + offset)): the pose in a world frame moved by `world_offset`. R^T is
        first made exactly orthonormal, and the translation computed from that rotation, so the
        camera centre stays exactly C (+ offset)."""
        C = self.C + np.asarray(world_offset, dtype=np.float64)
        R_cam_from_world = project_to_so3(self.R.T)
        return rigid(R_cam_from_world, -R_cam_from_world @ C)


def read_strecha_camera(path: str | Path) -> StrechaCamera:
    """Read a Strecha `.camera` file. Raises FormatError (file and line) when it does not have
    9 lines of 3 numbers (2 integers on the last), K is not a zero-skew upper-triangular
    calibration matrix, the distortion is not zero, or R is not a rotation."""
    path = Path(path)
    records = read_lines(path, "Strecha camera", skip_comments=False)
    if len(records) != 9:
        # point at the first extra line, or at the last line of a short file
        line = records[9][0] if len(records) > 9 else (records[-1][0] if records else None)
        raise FormatError(path, line, f"Strecha camera: expected 9 lines (K, distortion, R, C, size), got {len(records)}")
    rows = []
    for k, (line, fields) in enumerate(records[:8]):
        what = ["K row 1", "K row 2", "K row 3", "distortion", "R row 1", "R row 2", "R row 3", "centre C"][k]
        if len(fields) != 3:
            raise FormatError(path, line, f"{what}: expected 3 numbers, got {len(fields)}")
        rows.append(parse_floats(path, line, fields, what))
    line_of = [line for line, _ in records]
    K, dist, R, C = np.array(rows[0:3]), np.array(rows[3]), np.array(rows[4:7]), np.array(rows[7])
    if K[2].tolist() != [0.0, 0.0, 1.0] or K[1, 0] != 0 or K[0, 1] != 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise FormatError(path, line_of[0], f"K is not a zero-skew calibration matrix [[fx 0 cx] [0 fy cy] [0 0 1]]: {K.tolist()}")
    if np.any(dist != 0):
        raise FormatError(path, line_of[3], f"non-zero distortion {dist.tolist()} is not supported (the images are undistorted)")
    if not np.allclose(R.T @ R, np.eye(3), atol=_ROTATION_TOLERANCE) or np.linalg.det(R) <= 0:
        raise FormatError(path, line_of[4], "R (lines 5-7) is not a rotation matrix")
    line, fields = records[8]
    if len(fields) != 2:
        raise FormatError(path, line, f"image size: expected 'width height', got {len(fields)} field(s)")
    width = parse_positive_int(path, line, fields[0], "width")
    height = parse_positive_int(path, line, fields[1], "height")
    return StrechaCamera(K=K, R=R, C=C, width=width, height=height)


def scene_cameras(scene_dir: str | Path) -> list[tuple[str, StrechaCamera]]:
    """[(image file name, camera)] of a scene, sorted by name: every image under `images/` that
    has a ground-truth camera. A camera whose image is missing is an error."""
    scene_dir = Path(scene_dir)
    cam_dir, img_dir = scene_dir / "gt_dense_cameras", scene_dir / "images"
    if not cam_dir.is_dir():
        raise FormatError(cam_dir, None, "Strecha scene: no gt_dense_cameras folder")
    cameras = []
    for cam_file in sorted(cam_dir.glob("*.camera")):
        image_name = cam_file.name[: -len(".camera")]
        if not (img_dir / image_name).is_file():
            raise FormatError(img_dir / image_name, None, f"Strecha scene: image of {cam_file.name} is missing")
        cameras.append((image_name, read_strecha_camera(cam_file)))
    if not cameras:
        raise FormatError(cam_dir, None, "Strecha scene: no .camera files")
    return cameras


def default_world_offsets(scene_names: Sequence[str]) -> dict[str, tuple[float, float, float]]:
    """{scene: offset}: the first site stays where it is, every other site moves by a further
    SITE_SPACING_M on x. Scenes of one site (STRECHA_SITES) get the same offset."""
    sites: list[str] = []
    offsets = {}
    for name in scene_names:
        site = STRECHA_SITES.get(name, name)
        if site not in sites:
            sites.append(site)
        offsets[name] = (SITE_SPACING_M * sites.index(site), 0.0, 0.0)
    return offsets


def import_strecha(scene_dirs: Sequence[Path] | Path, out_dir: str | Path, query_every: int = 3,
                   query_remainder: int = 1, pixel_offset: float = PIXEL_OFFSET,
                   world_offsets: Mapping[str, Sequence[float]] | None = None,
                   name: str | None = None) -> Path:
    """Import Strecha scenes as one dataset in `out_dir`; returns the manifest path.

    Writes `model/` (binary COLMAP model of the map images, index i % query_every !=
    query_remainder, with ground-truth poses and no points), `queries.txt` (hloc query list with
    intrinsics), `ground_truth.txt` (the queries' cam_from_world) and `dataset.json`. Images are
    referenced, not copied. `world_offsets` overrides `default_world_offsets`."""
    scene_dirs = [Path(scene_dirs)] if isinstance(scene_dirs, (str, Path)) else [Path(d) for d in scene_dirs]
    if not scene_dirs:
        raise ConfigError("import_strecha needs at least one scene folder")
    if query_every < 1 or not 0 <= query_remainder < query_every:
        raise ConfigError(f"need query_every >= 1 and 0 <= query_remainder < query_every, got {query_every}, {query_remainder}")
    scene_dirs = [d.resolve() for d in scene_dirs]
    names = [d.name for d in scene_dirs]
    if len(set(names)) != len(names):
        raise ConfigError(f"scene folder names must be unique (they prefix image names): {names}")
    for d in scene_dirs:
        if not d.is_dir():
            raise FormatError(d, None, "Strecha scene: no such folder")
    root = Path(os.path.commonpath([d.parent for d in scene_dirs]))
    offsets = default_world_offsets(names) if world_offsets is None else {k: tuple(map(float, v)) for k, v in world_offsets.items()}
    missing = [n for n in names if n not in offsets]
    if missing:
        raise ConfigError(f"world_offsets lacks scene(s) {missing}")

    out_dir = Path(out_dir)
    rec = pycolmap.Reconstruction()
    queries: list[QueryEntry] = []
    ground_truth: dict[str, pycolmap.Rigid3d] = {}
    for scene_dir, scene in zip(scene_dirs, names):
        prefix = scene_dir.relative_to(root).as_posix()
        cameras = scene_cameras(scene_dir)
        for index, (image_name, cam) in enumerate(cameras):
            rel = f"{prefix}/images/{image_name}"
            pose = cam.cam_from_world(offsets[scene])
            camera = cam.colmap_camera(pixel_offset)
            if index % query_every == query_remainder:
                queries.append(QueryEntry(rel, camera))
                ground_truth[rel] = pose
            else:
                add_posed_image(rec, rel, camera, pose)
        logger.info("%s: %d images (%d map, %d queries)", scene, len(cameras),
                    sum(1 for i in range(len(cameras)) if i % query_every != query_remainder),
                    sum(1 for i in range(len(cameras)) if i % query_every == query_remainder))

    model = write_model(rec, out_dir / "model")
    manifest = DatasetManifest(
        name=name or "strecha-" + "+".join(names),
        images=root,
        model=model.resolve(),
        queries=write_query_list(queries, out_dir / "queries.txt").resolve() if queries else None,
        ground_truth=write_poses(ground_truth, out_dir / "ground_truth.txt").resolve() if queries else None,
        world_offsets={k: v for k, v in offsets.items() if k in names and any(v)},
    )
    return save_manifest(manifest, out_dir / "dataset.json")
