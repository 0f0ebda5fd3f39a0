"""NVM_V3 models (VisualSFM): reader, writer and conversion to a pycolmap Reconstruction.

File layout (whitespace-separated, one record per line):

    NVM_V3 [FixedK fx cx fy cy]
    <number of cameras>
    <name> <focal> <qw qx qy qz> <cx cy cz> <radial distortion> 0      (one line per camera)
    <number of points>
    <x y z> <r g b> <number of measurements> (<image index> <feature index> <mx my>)...
    [further models: count lines and records again; a 0 count ends the file]

Conventions (the ones that bite):
- The quaternion is the world-to-camera rotation R (w, x, y, z), and the three numbers after
  it are the camera CENTRE C, not a translation: cam_from_world = (R, -R C).
- Measurements (mx, my) are relative to the image centre, which VisualSFM takes as the
  principal point; the file does not store image sizes, so converting needs them. In COLMAP's
  pixel convention (top-left pixel centre at (0.5, 0.5)) the centre is (W/2, H/2), hence
  x_colmap = mx + W/2. COLMAP's own NVM export writes x - principal point, the inverse of this.
- One radial coefficient k_nvm per camera, applied to measurements in normalised
  coordinates (undistorting: u = m (1 + k_nvm |m / f|^2)). COLMAP's SIMPLE_RADIAL distorts
  instead (m = u (1 + k |u|^2)); to first order k = -k_nvm, the relation COLMAP's exporter uses.
  The conversion reports the resulting error at the image corners (`radial_conversion_error_px`).

Only the first model of a multi-model file is read (the rest is logged and skipped);
`NVM_V3_R9T` (rotation matrices) is refused with a clear error.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from ..core.errors import FormatError
from ..core.geometry import camera_center, quat_wxyz, rigid, rotation_from_wxyz
from .colmap import add_posed_image
from .text import format_float, parse_float, parse_floats

logger = logging.getLogger(__name__)

NVM_HEADER = "NVM_V3"
_CAMERA_FIELDS = 11  # name focal qw qx qy qz cx cy cz radial 0
_POINT_FIELDS = 7  # x y z r g b n, then 4 per measurement
_QUATERNION_TOLERANCE = 1e-3  # files written with 6 significant digits are off by ~1e-6


@dataclass(frozen=True, eq=False)
class NVMCamera:
    """One NVM camera (a registered image).

    quaternion_wxyz: world-to-camera rotation; center `[3]`: camera centre in world coordinates;
    radial: VisualSFM's measurement-undistortion coefficient (normalised coordinates)."""

    name: str
    focal: float
    quaternion_wxyz: tuple[float, float, float, float]
    center: np.ndarray
    radial: float = 0.0

    def cam_from_world(self) -> pycolmap.Rigid3d:
        R = rotation_from_wxyz(self.quaternion_wxyz).matrix()
        return rigid(R, -R @ np.asarray(self.center, dtype=np.float64))

    @classmethod
    def from_pose(cls, name: str, focal: float, cam_from_world: pycolmap.Rigid3d, radial: float = 0.0) -> "NVMCamera":
        qw, qx, qy, qz = (float(v) for v in quat_wxyz(cam_from_world.rotation))
        return cls(name, float(focal), (qw, qx, qy, qz), camera_center(cam_from_world), float(radial))


@dataclass(frozen=True, eq=False)
class NVMModel:
    """An NVM model as arrays. Points: xyz `[P x 3]` float64, rgb `[P x 3]` uint8.
    Measurements (M in all), grouped by point in file order: point `[M]` (point index),
    image `[M]` (camera index), feature `[M]` (feature index in its image), xy `[M x 2]`
    (pixels relative to the image centre). fixed_k: (fx, cx, fy, cy) from a `FixedK` header."""

    cameras: tuple[NVMCamera, ...]
    xyz: np.ndarray
    rgb: np.ndarray
    point: np.ndarray
    image: np.ndarray
    feature: np.ndarray
    xy: np.ndarray
    fixed_k: tuple[float, float, float, float] | None = None

    @property
    def num_points(self) -> int:
        return len(self.xyz)


def _records(path: Path) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, fields) of the non-blank lines, streamed (NVM files reach GBs)."""
    if not path.is_file():
        raise FormatError(path, None, "NVM model: no such file")
    try:
        with path.open("r", encoding="utf-8") as f:
            for number, line in enumerate(f, start=1):
                fields = line.split()
                if fields:
                    yield number, fields
    except UnicodeDecodeError as e:
        raise FormatError(path, None, f"NVM model: not UTF-8 text ({e.reason})") from None


def _count(path: Path, record: tuple[int, list[str]] | None, what: str) -> int:
    if record is None:
        raise FormatError(path, None, f"NVM model: file ends before the {what} count")
    line, fields = record
    if len(fields) != 1:
        raise FormatError(path, line, f"bad {what} count line: expected one integer, got {' '.join(fields)[:80]!r}")
    try:
        value = int(fields[0])
    except ValueError:
        raise FormatError(path, line, f"bad {what} count line: {fields[0]!r} is not an integer") from None
    if value < 0:
        raise FormatError(path, line, f"bad {what} count line: {value} is negative")
    return value


def _index(path: Path, line: int, token: str, what: str, limit: int | None = None) -> int:
    try:
        value = int(token)
    except ValueError:
        raise FormatError(path, line, f"{what}: {token!r} is not an integer") from None
    if value < 0 or (limit is not None and value >= limit):
        bound = f" (0..{limit - 1})" if limit is not None else ""
        raise FormatError(path, line, f"{what}: {value} is out of range{bound}")
    return value


def read_nvm(path: str | Path, progress: bool = True) -> NVMModel:
    """Read the first model of an NVM_V3 file. Raises FormatError (file and line) on a missing
    header, a bad count line, a short or long camera/point line, a non-numeric value, a
    non-unit quaternion, a non-positive focal length, or a measurement naming a camera index
    that does not exist."""
    path = Path(path)
    records = _records(path)
    first = next(records, None)
    if first is None or not first[1][0].startswith("NVM_V3"):
        raise FormatError(path, first[0] if first else None, f"NVM model: expected header {NVM_HEADER!r}")
    line, fields = first
    if fields[0] != NVM_HEADER:
        raise FormatError(path, line, f"NVM model: variant {fields[0]!r} is not supported (only {NVM_HEADER})")
    fixed_k = None
    if len(fields) > 1:
        if fields[1] != "FixedK" or len(fields) != 6:
            raise FormatError(path, line, f"NVM header: expected 'NVM_V3' or 'NVM_V3 FixedK fx cx fy cy', got {' '.join(fields)!r}")
        fixed_k = tuple(parse_floats(path, line, fields[2:], "FixedK"))

    num_cameras = _count(path, next(records, None), "camera")
    cameras = []
    for _ in range(num_cameras):
        record = next(records, None)
        if record is None:
            raise FormatError(path, None, f"NVM model: file ends after {len(cameras)} of {num_cameras} cameras")
        line, fields = record
        if len(fields) != _CAMERA_FIELDS:
            raise FormatError(path, line, f"camera line: expected {_CAMERA_FIELDS} fields "
                              f"'name focal qw qx qy qz cx cy cz radial 0', got {len(fields)}")
        focal, qw, qx, qy, qz, cx, cy, cz, radial = parse_floats(path, line, fields[1:10], "focal qw qx qy qz cx cy cz radial")
        if focal <= 0:
            raise FormatError(path, line, f"camera {fields[0]!r}: focal length {focal} is not positive")
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(norm - 1.0) > _QUATERNION_TOLERANCE:
            raise FormatError(path, line, f"camera {fields[0]!r}: quaternion (qw qx qy qz) has norm {norm:.6g}, not 1")
        cameras.append(NVMCamera(fields[0], focal, (qw / norm, qx / norm, qy / norm, qz / norm),
                                 np.array([cx, cy, cz]), radial))

    num_points = _count(path, next(records, None), "point") if num_cameras else 0
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # per chunk: xyz, rgb, n, measurements
    chunk: list[tuple[int, list[str]]] = []
    with tqdm(total=num_points, desc=f"read {path.name}", unit="pt", disable=not progress or num_points < 100_000) as bar:
        for p in range(num_points):
            record = next(records, None)
            if record is None:
                raise FormatError(path, None, f"NVM model: file ends after {p} of {num_points} points")
            chunk.append(record)
            if len(chunk) == _CHUNK or p == num_points - 1:
                parts.append(_point_chunk(path, chunk, num_cameras))
                bar.update(len(chunk))
                chunk = []
    rest = next(records, None)
    if rest is not None and rest[1] != ["0"]:
        logger.warning("%s:%d: further NVM models follow; only the first is read", path, rest[0])
    xyz = np.concatenate([c[0] for c in parts]) if parts else np.zeros((0, 3))
    rgb = np.concatenate([c[1] for c in parts]) if parts else np.zeros((0, 3), np.uint8)
    counts = np.concatenate([c[2] for c in parts]) if parts else np.zeros(0, np.int64)
    m = np.concatenate([c[3] for c in parts]) if parts else np.zeros((0, 4))
    point = np.repeat(np.arange(num_points), counts).astype(np.int64)
    logger.debug("read NVM %s: %d cameras, %d points, %d measurements", path, len(cameras), num_points, len(point))
    return NVMModel(
        cameras=tuple(cameras), xyz=xyz, rgb=rgb, point=point, image=m[:, 0].astype(np.int64),
        feature=m[:, 1].astype(np.int64), xy=m[:, 2:4].copy(), fixed_k=fixed_k,
    )


_CHUNK = 20_000  # point lines converted at once (numpy's bulk conversion is ~50x a per-field parse)


def _point_chunk(path: Path, chunk: list[tuple[int, list[str]]], num_cameras: int):
    """(xyz [C x 3], rgb [C x 3], measurement counts [C], measurements [M x 4]: image,
    feature, x, y) of C point lines, converted in bulk; when anything is off, the lines are
    re-read one by one so the error names the first bad line and field."""
    lengths = np.array([len(f) for _, f in chunk])
    try:
        values = np.array([t for _, f in chunk for t in f], dtype=np.float64)
    except ValueError:
        values = None
    if values is not None and lengths.min() >= _POINT_FIELDS:
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        head = values[starts[:, None] + np.arange(_POINT_FIELDS)]
        n = head[:, 6]
        keep = np.ones(len(values), dtype=bool)
        keep[(starts[:, None] + np.arange(_POINT_FIELDS)).ravel()] = False
        body = values[keep].reshape(-1, 4) if lengths.sum() == len(values) and keep.sum() % 4 == 0 else None
        if (body is not None and np.all(lengths == _POINT_FIELDS + 4 * n) and np.all(np.isfinite(values))
                and _integers(head[:, 3:7], 0, None) and np.all(head[:, 3:6] <= 255)
                and _integers(body[:, :2], 0, None) and np.all(body[:, 0] < num_cameras)):
            return head[:, :3], head[:, 3:6].astype(np.uint8), n.astype(np.int64), body
    rows = [_checked_point(path, line, fields, num_cameras) for line, fields in chunk]  # raises at the bad line
    return (np.array([r[:3] for r in rows]), np.array([r[3:6] for r in rows], dtype=np.uint8),
            np.array([int(r[6]) for r in rows], dtype=np.int64),
            np.concatenate([r[_POINT_FIELDS:] for r in rows]).reshape(-1, 4))


def _integers(a: np.ndarray, low: int, high: int | None) -> bool:
    return bool(np.all(a == np.floor(a)) and np.all(a >= low) and (high is None or np.all(a < high)))


def _checked_point(path: Path, line: int, fields: list[str], num_cameras: int) -> np.ndarray:
    """A point line's numbers, field by field, raising FormatError at the first bad one."""
    if len(fields) < _POINT_FIELDS:
        raise FormatError(path, line, f"point line: expected 'x y z r g b n measurements...', got {len(fields)} field(s)")
    values = parse_floats(path, line, fields[:3], "point xyz")
    values += [_index(path, line, t, "point colour", 256) for t in fields[3:6]]
    n = _index(path, line, fields[6], "number of measurements")
    if len(fields) != _POINT_FIELDS + 4 * n:
        raise FormatError(path, line, f"point line: {n} measurement(s) need {_POINT_FIELDS + 4 * n} fields, got {len(fields)}")
    values.append(n)
    for k in range(n):
        s = _POINT_FIELDS + 4 * k
        values += [_index(path, line, fields[s], f"measurement {k} image index", num_cameras),
                   _index(path, line, fields[s + 1], f"measurement {k} feature index"),
                   parse_float(path, line, fields[s + 2], f"measurement {k} x"),
                   parse_float(path, line, fields[s + 3], f"measurement {k} y")]
    return np.array(values, dtype=np.float64)


def write_nvm(model: NVMModel, path: str | Path) -> Path:
    """Write `model` as an NVM_V3 file (full float precision). Returns the path."""
    path = Path(path)
    out = [NVM_HEADER + ("" if model.fixed_k is None else " FixedK " + " ".join(format_float(v) for v in model.fixed_k)),
           "", str(len(model.cameras))]
    for cam in model.cameras:
        if not cam.name or any(c.isspace() for c in cam.name):
            raise FormatError(path, None, f"cannot write camera name {cam.name!r}: empty or contains whitespace")
        values = [cam.focal, *cam.quaternion_wxyz, *cam.center, cam.radial]
        out.append(cam.name + " " + " ".join(format_float(v) for v in values) + " 0")
    out += ["", str(model.num_points)]
    order = np.argsort(model.point, kind="stable")
    starts = np.searchsorted(model.point[order], np.arange(model.num_points + 1))
    for p in range(model.num_points):
        m = order[starts[p]:starts[p + 1]]
        fields = [format_float(v) for v in model.xyz[p]] + [str(int(c)) for c in model.rgb[p]] + [str(len(m))]
        for k in m:
            fields += [str(int(model.image[k])), str(int(model.feature[k])),
                       format_float(model.xy[k, 0]), format_float(model.xy[k, 1])]
        out.append(" ".join(fields))
    out += ["", "0", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(out), encoding="utf-8")
    return path


def subset_nvm(model: NVMModel, keep: list[int], min_track_length: int = 2) -> NVMModel:
    """The NVM model restricted to cameras `keep` (indices): other cameras' measurements are
    dropped, then points with fewer than `min_track_length` measurements (a map must not
    contain what only the queries saw)."""
    new_index = np.full(len(model.cameras), -1, dtype=np.int64)
    new_index[keep] = np.arange(len(keep))
    m = new_index[model.image] >= 0
    counts = np.bincount(model.point[m], minlength=model.num_points)
    good = counts >= min_track_length
    m &= good[model.point]
    new_point = np.cumsum(good) - 1
    return NVMModel(cameras=tuple(model.cameras[k] for k in keep), xyz=model.xyz[good], rgb=model.rgb[good],
                    point=new_point[model.point[m]], image=new_index[model.image[m]], feature=model.feature[m],
                    xy=model.xy[m], fixed_k=model.fixed_k)


def colmap_camera(cam: NVMCamera, width: int, height: int) -> pycolmap.Camera:
    """SIMPLE_RADIAL camera of an NVM camera for a `width` x `height` image: focal as stored,
    principal point at the image centre (W/2, H/2) in COLMAP pixels, k = -radial (first order)."""
    return pycolmap.Camera(model="SIMPLE_RADIAL", width=int(width), height=int(height),
                           params=[cam.focal, width / 2.0, height / 2.0, -cam.radial])


def radial_conversion_error_px(cam: NVMCamera, width: int, height: int) -> float:
    """Largest pixel error, along the radius up to the image corner, of `colmap_camera`'s
    SIMPLE_RADIAL model against VisualSFM's exact measurement model. 0 for radial == 0."""
    if cam.radial == 0:
        return 0.0
    r_d = np.linspace(0.0, math.hypot(width, height) / 2.0, 64) / cam.focal  # distorted, normalised
    r_u = r_d * (1 + cam.radial * r_d ** 2)  # VisualSFM: undistorted radius of a measurement
    r_back = r_u * (1 - cam.radial * r_u ** 2)  # SIMPLE_RADIAL's distortion of it
    return float(np.max(np.abs(r_back - r_d)) * cam.focal)


def to_centered(xy_colmap: np.ndarray, width: int, height: int) -> np.ndarray:
    """COLMAP pixels `[N x 2]` -> NVM measurements (relative to the image centre)."""
    return np.asarray(xy_colmap, dtype=np.float64) - [width / 2.0, height / 2.0]


def from_centered(xy_nvm: np.ndarray, width: int, height: int) -> np.ndarray:
    """NVM measurements `[N x 2]` -> COLMAP pixels (top-left pixel centre at (0.5, 0.5))."""
    return np.asarray(xy_nvm, dtype=np.float64) + [width / 2.0, height / 2.0]


def nvm_to_reconstruction(model: NVMModel, image_size: Callable[[str], tuple[int, int]] | Mapping[str, tuple[int, int]],
                          rename: Callable[[str], str] | None = None, max_distortion_error_px: float = 1.0,
                          source: str | Path = "<nvm>") -> pycolmap.Reconstruction:
    """A pycolmap Reconstruction of an NVM model, in COLMAP conventions.

    `image_size(nvm name)` (or a mapping) gives (width, height) of each image, needed because
    measurements are relative to the image centre. `rename` maps NVM names to the image names
    to store (e.g. strip './', fix the extension). Each image gets its own SIMPLE_RADIAL camera
    (`colmap_camera`); identical cameras are shared. points2D of an image are its measurements
    in file order, converted to COLMAP pixels; point ids are 1 + the NVM point index. Raises
    FormatError when the SIMPLE_RADIAL approximation of a camera's distortion errs by more
    than `max_distortion_error_px` at the image corners, or two cameras map to one name."""
    size_of = image_size.__getitem__ if isinstance(image_size, Mapping) else image_size
    rename = rename or (lambda n: n)
    rec = pycolmap.Reconstruction()
    image_ids, sizes = [], []
    for cam in tqdm(model.cameras, desc="NVM cameras", unit="image", disable=len(model.cameras) < 1000):
        width, height = (int(v) for v in size_of(cam.name))
        error = radial_conversion_error_px(cam, width, height)
        if error > max_distortion_error_px:
            raise FormatError(source, None, f"camera {cam.name!r}: radial distortion {cam.radial:g} cannot be converted "
                              f"to SIMPLE_RADIAL within {max_distortion_error_px:g} px (error {error:.2f} px at the corners)")
        name = rename(cam.name)
        if rec.find_image_with_name(name) is not None:
            raise FormatError(source, None, f"two NVM cameras are the same image {name!r}")
        image_ids.append(add_posed_image(rec, name, colmap_camera(cam, width, height), cam.cam_from_world()))
        sizes.append((width, height))
    # points2D per image, in file order of the measurements
    sizes_arr = np.array(sizes, dtype=np.float64).reshape(-1, 2)
    pixels = model.xy + sizes_arr[model.image] / 2.0 if len(model.xy) else model.xy
    order = np.argsort(model.image, kind="stable")
    slot = np.empty(len(order), dtype=np.int64)  # index of each measurement within its image
    counts = np.bincount(model.image, minlength=len(model.cameras)) if len(order) else np.zeros(len(model.cameras), int)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, int)
    slot[order] = np.arange(len(order)) - np.repeat(starts, counts)
    for k, image_id in enumerate(image_ids):
        if counts[k]:
            pts = pixels[order[starts[k]:starts[k] + counts[k]]]
            rec.image(image_id).points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in pts])
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(model.num_points)]
    for p, i, s in zip(model.point.tolist(), model.image.tolist(), slot.tolist()):
        tracks[p].append((image_ids[i], s))
    for p in tqdm(range(model.num_points), desc="NVM points", unit="pt", disable=model.num_points < 100_000):
        track = pycolmap.Track()
        for image_id, s in tracks[p]:
            track.add_element(image_id, s)
        point = pycolmap.Point3D()
        point.xyz = model.xyz[p]
        point.color = model.rgb[p]
        point.track = track
        rec.add_point3D_with_id(p + 1, point)
    if model.num_points:
        rec.update_point_3d_errors()
    return rec
