"""Extended CMU Seasons (Badino et al.; Sattler et al.), as distributed on visuallocalization.net
and as hloc's CMU pipeline reads it.

Expected layout:

    ROOT/intrinsics.txt   (or ROOT/camera-intrinsics/*.txt, or slice{N}/camera-intrinsics/*.txt)
                          one line per camera: `c0 OPENCV 1024 768 fx fy cx cy k1 k2 p1 p2`
    ROOT/slice{N}/database/img_XXXXX_c0_<t>us.jpg                       map images
    ROOT/slice{N}/query/img_XXXXX_c1_<t>us.jpg                          query images
    ROOT/slice{N}/sparse/{cameras,images,points3D}.{bin|txt}            map model (COLMAP), or
    ROOT/slice{N}/sparse/*.nvm                                          map model (NVM)
    ROOT/slice{N}/test-images-{N}.txt                                   query basenames, one per line

The camera of an image is the `cN` field of its name. Each slice is its own map and its own
prepared dataset (`out/slice{N}/dataset.json`), with the slice folder as images root and
names `database/<basename>` and `query/<basename>`. Slices 2-6 (urban) and 13-21 (suburban,
park) are the test slices; the benchmark takes one result file with all slices concatenated
and basenames (storage.submission.merge_cmu_slices). No public ground truth.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import pycolmap

from ...core.errors import FormatError, FuseLocError
from ..colmap import detect_model_format, read_model
from ..nvm import nvm_to_reconstruction, read_nvm
from ..queries import QueryEntry, parse_camera_fields
from ..text import read_lines
from .common import CheckReport, read_image_sizes, resolve_image_name, write_prepared

logger = logging.getLogger(__name__)

URBAN_SLICES = tuple(range(2, 9))
SUBURBAN_SLICES = tuple(range(9, 18))
PARK_SLICES = tuple(range(18, 26))
TEST_SLICES = (2, 3, 4, 5, 6, 13, 14, 15, 16, 17, 18, 19, 20, 21)
_CAMERA_IN_NAME = re.compile(r"_(c\d+)_")


def slice_environment(slice_id: int) -> str:
    """'urban', 'suburban' or 'park' (the benchmark reports them separately)."""
    for env, ids in (("urban", URBAN_SLICES), ("suburban", SUBURBAN_SLICES), ("park", PARK_SLICES)):
        if slice_id in ids:
            return env
    raise FuseLocError(f"CMU slice {slice_id} does not exist (slices 2-25)")


def camera_of(name: str) -> str | None:
    """'c0' of 'img_00122_c0_1303398474779439us.jpg' (None when the name has no camera field)."""
    m = _CAMERA_IN_NAME.search(Path(name).name)
    return m.group(1) if m else None


def read_cmu_intrinsics(path: str | Path) -> dict[str, pycolmap.Camera]:
    """Read `cN MODEL WIDTH HEIGHT params...` lines into {camera: Camera}. Raises FormatError
    (file and line) on a short line, an unknown model, a wrong number of params, a bad number
    or a camera given twice."""
    path = Path(path)
    cameras: dict[str, pycolmap.Camera] = {}
    for line, fields in read_lines(path, "CMU intrinsics"):
        cam, camera = parse_camera_fields(path, line, fields, label="CAMERA")
        if cam in cameras:
            raise FormatError(path, line, f"camera {cam!r} given twice")
        cameras[cam] = camera
    return cameras


def intrinsics_files(root: Path, slice_dir: Path | None = None) -> list[Path]:
    """The intrinsics files that apply to a slice: its own camera-intrinsics/ folder first,
    then the root's camera-intrinsics/ folder, then ROOT/intrinsics.txt."""
    found = []
    for folder in ([slice_dir / "camera-intrinsics"] if slice_dir else []) + [root / "camera-intrinsics"]:
        if folder.is_dir():
            found += sorted(p for p in folder.iterdir() if p.suffix == ".txt" and p.is_file())
    if (root / "intrinsics.txt").is_file():
        found.append(root / "intrinsics.txt")
    return found


def _cameras(root: Path, slice_dir: Path) -> dict[str, pycolmap.Camera]:
    cameras: dict[str, pycolmap.Camera] = {}
    for path in intrinsics_files(root, slice_dir):
        for cam, camera in read_cmu_intrinsics(path).items():
            cameras.setdefault(cam, camera)  # the most specific file wins
    return cameras


def slice_ids(root: Path) -> list[int]:
    """Slice numbers of the `slice{N}` folders under root, sorted."""
    return sorted(int(m.group(1)) for p in root.iterdir() if (m := re.fullmatch(r"slice(\d+)", p.name)) and p.is_dir())


def _model_source(slice_dir: Path) -> Path:
    """slice/sparse (COLMAP) or the .nvm file in slice/sparse; FormatError when neither."""
    sparse = slice_dir / "sparse"
    nvms = sorted(sparse.glob("*.nvm")) if sparse.is_dir() else []
    try:
        detect_model_format(sparse)
        return sparse
    except FormatError as e:
        if len(nvms) == 1:
            return nvms[0]
        if len(nvms) > 1:
            raise FormatError(sparse, None, f"several NVM models ({', '.join(p.name for p in nvms)}); keep one") from None
        raise FormatError(sparse, None, f"no map model: neither a COLMAP model nor one .nvm file ({e})") from None


def _query_list(slice_dir: Path, slice_id: int) -> Path:
    return slice_dir / f"test-images-{slice_id}.txt"


def read_slice_queries(root: Path, slice_id: int) -> list[QueryEntry]:
    """Queries of a slice as `query/<basename>` with their camera's intrinsics. Raises
    FormatError naming the list file and line of a query whose camera has no intrinsics."""
    slice_dir = root / f"slice{slice_id}"
    cameras = _cameras(root, slice_dir)
    path = _query_list(slice_dir, slice_id)
    queries = []
    for line, fields in read_lines(path, "CMU query list"):
        name = Path(fields[0]).name
        cam = camera_of(name)
        if cam is None:
            raise FormatError(path, line, f"query {name!r}: no camera field (img_N_cK_T.jpg) in the name")
        if cam not in cameras:
            where = ", ".join(str(p) for p in intrinsics_files(root, slice_dir)) or "no intrinsics file found"
            raise FormatError(path, line, f"query {name!r}: camera {cam!r} has no intrinsics ({where})")
        queries.append(QueryEntry(f"query/{name}", cameras[cam]))
    return queries


def check_cmu(root: str | Path, slices=None) -> CheckReport:
    """Inspect an Extended CMU Seasons download (all slice folders, or `slices`)."""
    root = Path(root)
    report = CheckReport("cmu", root)
    if not report.require_dir(root, "dataset root"):
        return report
    ids = list(slices) if slices else slice_ids(root)
    if not ids:
        report.problem(f"no slice folders (slice2, slice3, ...) in {root}")
    if not intrinsics_files(root) and not any(intrinsics_files(root, root / f"slice{i}") for i in ids):
        report.problem(f"missing camera intrinsics: {root / 'intrinsics.txt'} or {root / 'camera-intrinsics'}/")
    for i in ids:
        slice_dir = root / f"slice{i}"
        if not report.require_dir(slice_dir, f"slice {i}"):
            continue
        for sub in ("database", "query"):
            report.require_dir(slice_dir / sub, f"slice {i} {sub} images")
        source = report.attempt(_model_source, slice_dir)
        if source is not None:
            model_names = report.attempt(_model_image_names, source)
            if model_names is not None:
                report.counts[f"slice{i} map images"] = len(model_names)
                report.missing([slice_dir / "database" / n for n in model_names
                                if resolve_image_name(slice_dir / "database", n) is None], f"slice {i} map images")
        if report.require_file(_query_list(slice_dir, i), f"slice {i} query list"):
            queries = report.attempt(read_slice_queries, root, i)
            if queries is not None:
                report.counts[f"slice{i} queries"] = len(queries)
                report.missing([slice_dir / q.name for q in queries if not (slice_dir / q.name).is_file()], f"slice {i} query images")
    return report


def _model_image_names(source: Path) -> list[str]:
    if source.suffix == ".nvm":
        return [_database_name(c.name) for c in read_nvm(source, progress=False).cameras]
    return [_database_name(im.name) for im in read_model(source).images.values()]


def _database_name(name: str) -> str:
    """Name relative to slice/database/ of a model's image name (basename or database/...)."""
    return Path(name.replace("\\", "/")).name


def prepare_cmu_slice(root: str | Path, slice_id: int, out_dir: str | Path) -> Path:
    """Prepare one slice in `out_dir` (model with names `database/<basename>`, queries
    `query/<basename>`); returns its dataset.json."""
    root = Path(root)
    check_cmu(root, [slice_id]).raise_for_problems()
    slice_dir = root / f"slice{slice_id}"
    database = slice_dir / "database"
    source = _model_source(slice_dir)
    if source.suffix == ".nvm":
        nvm = read_nvm(source)
        names = {c.name: resolve_image_name(database, _database_name(c.name)) for c in nvm.cameras}
        sizes = read_image_sizes(database, names.values())
        rec = nvm_to_reconstruction(nvm, lambda n: sizes[names[n]], rename=lambda n: f"database/{names[n]}", source=source)
    else:
        rec = read_model(source)
        for image in rec.images.values():
            image.name = f"database/{resolve_image_name(database, _database_name(image.name))}"
    return write_prepared(Path(out_dir), f"cmu-slice{slice_id}", slice_dir, rec, read_slice_queries(root, slice_id))


def prepare_cmu(root: str | Path, out_dir: str | Path, slices=None) -> list[Path]:
    """Prepare every slice folder (or `slices`) as `out_dir/slice{N}/dataset.json`."""
    root = Path(root)
    check_cmu(root, slices).raise_for_problems()
    ids = list(slices) if slices else slice_ids(root)
    return [prepare_cmu_slice(root, i, Path(out_dir) / f"slice{i}") for i in ids]
