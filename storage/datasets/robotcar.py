"""RobotCar Seasons v2 (Maddern et al.; Sattler et al.), as distributed on visuallocalization.net.

Expected layout:

    ROOT/images/overcast-reference/{left,rear,right}/<timestamp>.jpg    map images
    ROOT/images/<condition>/{left,rear,right}/<timestamp>.jpg           queries (dawn, dusk, night, ...)
    ROOT/3D-models/all-merged/all.nvm                                   NVM model of the map
    ROOT/intrinsics/{left,rear,right}_intrinsics.txt                    `fx 400.0` / `fy` / `cx` / `cy` lines
    ROOT/robotcar_v2_test.txt                                           (optional) the test queries, `camera/name`

Conventions:
- The NVM's measurements are relative to the image centre and its names are
  `./overcast-reference/rear/<t>.png` while the files are .jpg: names are resolved against
  `images/` (storage.datasets.common.resolve_image_name), sizes read from the files, and the
  measurements moved to COLMAP pixels (storage.nvm). The map's cameras are the NVM's own
  (focal, principal point at the centre), which is what its 3D points were optimised with.
- Query cameras come from the intrinsics files (as hloc does), taken as COLMAP pixel
  coordinates unchanged; the image size is read from the camera's first query image.
- Query names are `<condition>/<camera>/<t>.jpg` (relative to `images/`); with
  robotcar_v2_test.txt only the listed queries are kept (matched by `camera/timestamp`, the
  file's extension may differ). Submissions use `camera/name` (storage.submission).
- No ground truth is written: the training poses of robotcar_v2_train.txt are not used.
"""
from __future__ import annotations

import logging
from pathlib import Path

import pycolmap

from ...core.errors import FormatError
from ..nvm import nvm_to_reconstruction, read_nvm
from ..queries import QueryEntry
from ..text import parse_float, read_lines
from .common import CheckReport, read_image_sizes, resolve_image_name, write_prepared

logger = logging.getLogger(__name__)

CAMERAS = ("left", "rear", "right")
REFERENCE = "overcast-reference"
CONDITIONS = ("dawn", "dusk", "night", "night-rain", "overcast-summer", "overcast-winter", "rain", "snow", "sun")
NVM = Path("3D-models") / "all-merged" / "all.nvm"
TEST_LIST = "robotcar_v2_test.txt"
_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")


def read_intrinsics(path: str | Path, size: tuple[int, int]) -> pycolmap.Camera:
    """Read one `<camera>_intrinsics.txt` (lines `fx VALUE`, `fy`, `cx`, `cy`) as a PINHOLE
    camera of `size` (width, height). Raises FormatError (file and line) on a short line, an
    unknown or repeated key, a bad number, or a missing key."""
    path = Path(path)
    values: dict[str, float] = {}
    for line, fields in read_lines(path, "RobotCar intrinsics"):
        if len(fields) != 2:
            raise FormatError(path, line, f"expected 'KEY VALUE' (one of {', '.join(_INTRINSIC_KEYS)}), got {len(fields)} field(s)")
        key = fields[0]
        if key not in _INTRINSIC_KEYS:
            raise FormatError(path, line, f"unknown key {key!r}; expected {', '.join(_INTRINSIC_KEYS)}")
        if key in values:
            raise FormatError(path, line, f"key {key!r} given twice")
        values[key] = parse_float(path, line, fields[1], key)
    missing = [k for k in _INTRINSIC_KEYS if k not in values]
    if missing:
        raise FormatError(path, None, f"RobotCar intrinsics: missing {', '.join(missing)}")
    return pycolmap.Camera(model="PINHOLE", width=size[0], height=size[1],
                           params=[values["fx"], values["fy"], values["cx"], values["cy"]])


def _query_names(images: Path) -> list[str]:
    names = []
    for condition in CONDITIONS:
        for cam in CAMERAS:
            folder = images / condition / cam
            if folder.is_dir():
                names += sorted(f"{condition}/{cam}/{p.name}" for p in folder.iterdir() if p.is_file())
    return names


def _key(name: str) -> str:
    """`camera/timestamp` of a RobotCar image name, whatever the condition prefix or extension."""
    parts = name.replace("\\", "/").split("/")
    return f"{parts[-2]}/{parts[-1].rsplit('.', 1)[0]}" if len(parts) >= 2 else parts[-1].rsplit(".", 1)[0]


def _select_test(root: Path, names: list[str]) -> tuple[list[str], list[str]]:
    """(queries of robotcar_v2_test.txt found among `names`, listed names not found)."""
    listed = [fields[0] for _, fields in read_lines(root / TEST_LIST, "RobotCar test list")]
    by_key = {_key(n): n for n in names}
    return [by_key[_key(n)] for n in listed if _key(n) in by_key], [n for n in listed if _key(n) not in by_key]


def check_robotcar(root: str | Path) -> CheckReport:
    """Inspect a RobotCar Seasons v2 download (see module doc); every problem is named."""
    root = Path(root)
    report = CheckReport("robotcar", root)
    if not report.require_dir(root, "dataset root"):
        return report
    images = root / "images"
    if report.require_dir(images, "images"):
        report.require_dir(images / REFERENCE, "map images")
    for cam in CAMERAS:
        report.require_file(root / "intrinsics" / f"{cam}_intrinsics.txt", f"intrinsics of the {cam} camera")
    nvm = report.attempt(read_nvm, root / NVM) if report.require_file(root / NVM, "NVM model") else None
    if nvm is not None and images.is_dir():
        report.counts["map images"] = len(nvm.cameras)
        report.counts["map points"] = nvm.num_points
        report.missing([images / c.name for c in nvm.cameras if resolve_image_name(images, c.name) is None], "map images")
    if not images.is_dir():
        return report
    names = _query_names(images)
    if (root / TEST_LIST).is_file():
        selected = report.attempt(_select_test, root, names)
        if selected is not None:
            names, lacking = selected
            report.missing([images / "<condition>" / n for n in lacking], f"query images listed in {TEST_LIST}")
    report.counts["queries"] = len(names)
    if not names:
        report.problem(f"no query images in {images}/<condition>/<camera>/ (conditions: {', '.join(CONDITIONS)})")
    for cam in CAMERAS:
        path = root / "intrinsics" / f"{cam}_intrinsics.txt"
        if path.is_file():
            report.attempt(read_intrinsics, path, (1, 1))
    return report


def prepare_robotcar(root: str | Path, out_dir: str | Path) -> Path:
    """Prepare RobotCar Seasons v2 in `out_dir` (NVM converted to `model/`, queries with the
    intrinsics files' cameras); returns its dataset.json."""
    root = Path(root)
    check_robotcar(root).raise_for_problems()
    images = root / "images"
    nvm = read_nvm(root / NVM)
    names = {c.name: resolve_image_name(images, c.name) for c in nvm.cameras}
    sizes = read_image_sizes(images, names.values())
    rec = nvm_to_reconstruction(nvm, lambda n: sizes[names[n]], rename=names.__getitem__, source=root / NVM)

    query_names = _query_names(images)
    if (root / TEST_LIST).is_file():
        query_names, _ = _select_test(root, query_names)
    cameras = {}
    queries = []
    for name in query_names:
        cam = name.split("/")[-2]
        if cam not in cameras:
            cameras[cam] = read_intrinsics(root / "intrinsics" / f"{cam}_intrinsics.txt", read_image_sizes(images, [name])[name])
        queries.append(QueryEntry(name, cameras[cam]))
    return write_prepared(Path(out_dir), "robotcar-seasons-v2", images, rec, queries)
