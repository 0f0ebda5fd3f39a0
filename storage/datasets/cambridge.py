"""Cambridge Landmarks (Kendall et al., PoseNet), as distributed and as hloc prepares it.

Expected layout (ROOT is the folder holding the scene folders):

    ROOT/KingsCollege/seq1/frame00001.png ...          images (1920 x 1080)
    ROOT/KingsCollege/dataset_train.txt, dataset_test.txt
    ROOT/KingsCollege/reconstruction.nvm               (as distributed; used without hloc models)
    ROOT/CambridgeLandmarks_Colmap_Retriangulated_1024px/KingsCollege/
        empty_all/    COLMAP model of all images (train + test), poses and cameras, no points
        model_train/  COLMAP model of the training images with 3D points
        list_query.txt  test image names, one per line

`dataset_*.txt`: three header lines, then `name X Y Z W P Q R`: the camera CENTRE (X, Y, Z)
and the world-to-camera rotation quaternion (W, P, Q, R) = (qw, qx, qy, qz), i.e. the
convention of the VisualSFM reconstruction they were exported from (see storage.nvm), so
cam_from_world = (R, -R C). `check` compares these poses with the hloc model when both exist.

hloc's models were built on images downscaled to 1024 px while the images on disk are full
size: `rescale_to_images` detects this per camera and rescales the intrinsics (and points2D
where they are at model scale). With hloc models, the map is `model_train`, the queries are
`list_query.txt` with cameras from `empty_all` and the ground truth is `empty_all`'s poses
(as in hloc). Without them, the map is `reconstruction.nvm` restricted to the training images
(test images and their measurements removed), the query cameras come from the NVM and the
ground truth from `dataset_test.txt`.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap

from ...core.errors import FormatError, FuseLocError
from ...core.geometry import pose_error, rigid, rotation_from_wxyz
from ..colmap import read_model
from ..nvm import colmap_camera, nvm_to_reconstruction, read_nvm, subset_nvm
from ..queries import QueryEntry
from ..text import parse_floats, read_lines
from .common import (
    CheckReport,
    read_image_sizes,
    rescale_to_images,
    resolve_image_name,
    write_prepared,
)

logger = logging.getLogger(__name__)

SCENES = ("GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch")
# Column titles of the paper's Cambridge table, in its order.
SCENE_LABELS = {"GreatCourt": "Court", "KingsCollege": "King's", "OldHospital": "Hospital",
                "ShopFacade": "Shop", "StMarysChurch": "St. Mary's"}
HLOC_FOLDER = "CambridgeLandmarks_Colmap_Retriangulated_1024px"
_HEADER_LINES = 3


def read_pose_file(path: str | Path) -> dict[str, pycolmap.Rigid3d]:
    """Read `dataset_train.txt` / `dataset_test.txt` into {name: cam_from_world}. The first
    three lines are the header. Raises FormatError (file and line) on a short line, a bad
    number or a non-unit quaternion."""
    path = Path(path)
    poses = {}
    for line, fields in read_lines(path, "Cambridge pose list", skip_comments=False):
        if line <= _HEADER_LINES:
            continue
        if len(fields) != 8:
            raise FormatError(path, line, f"expected 'name X Y Z W P Q R' (8 fields), got {len(fields)}")
        x, y, z, qw, qx, qy, qz = parse_floats(path, line, fields[1:], "X Y Z W P Q R")
        norm = float(np.linalg.norm([qw, qx, qy, qz]))
        if abs(norm - 1) > 1e-3:
            raise FormatError(path, line, f"quaternion (W P Q R) has norm {norm:.6g}, not 1")
        R = rotation_from_wxyz([qw, qx, qy, qz]).matrix()
        poses[fields[0]] = rigid(R, -R @ np.array([x, y, z]))
    return poses


def read_name_list(path: str | Path, what: str = "image list") -> list[str]:
    """One image name per line (first field; blank lines skipped)."""
    return [fields[0] for _, fields in read_lines(path, what)]


def _scene_dirs(root: Path, scenes) -> list[str]:
    if scenes:
        return list(scenes)
    found = [s for s in SCENES if (root / s).is_dir()]
    return found or list(SCENES)


def check_cambridge(root: str | Path, scenes=None, hloc_dir: str | Path | None = None) -> CheckReport:
    """Inspect a Cambridge download (see module doc); every problem is named, nothing raises."""
    root = Path(root)
    report = CheckReport("cambridge", root)
    if not report.require_dir(root, "dataset root"):
        return report
    hloc = Path(hloc_dir) if hloc_dir else root / HLOC_FOLDER
    for scene in _scene_dirs(root, scenes):
        scene_dir = root / scene
        if not report.require_dir(scene_dir, f"scene {scene}"):
            continue
        prepared = hloc / scene
        if prepared.is_dir():
            before = len(report.problems)
            for sub in ("empty_all", "model_train"):
                report.require_dir(prepared / sub, f"hloc model of {scene}")
            report.require_file(prepared / "list_query.txt", f"hloc query list of {scene}")
            if len(report.problems) > before:
                continue
            empty_all = report.attempt(read_model, prepared / "empty_all")
            train = report.attempt(read_model, prepared / "model_train")
            names = report.attempt(read_name_list, prepared / "list_query.txt", "hloc query list")
            if empty_all is None or train is None or names is None:
                continue
            known = {im.name for im in empty_all.images.values()}
            lacking = [n for n in names if n not in known]
            if lacking:
                report.problem(f"{prepared / 'list_query.txt'}: {len(lacking)} query(ies) have no camera in empty_all "
                               f"(no intrinsics), e.g. {lacking[0]!r}")
            all_names = [im.name for im in train.images.values()] + names
            report.missing([scene_dir / n for n in all_names if not (scene_dir / n).is_file()], f"{scene} images")
            report.counts[f"{scene} map images"] = train.num_images()
            report.counts[f"{scene} map points"] = train.num_points3D()
            report.counts[f"{scene} queries"] = len(names)
            test_txt = scene_dir / "dataset_test.txt"
            if test_txt.is_file():
                _compare_poses(report, test_txt, empty_all)
        else:
            report.require_file(scene_dir / "dataset_train.txt", f"{scene} training poses")
            report.require_file(scene_dir / "dataset_test.txt", f"{scene} test poses")
            if not report.require_file(scene_dir / "reconstruction.nvm",
                                       f"{scene} model (or the hloc models in {prepared})"):
                continue
            train = report.attempt(read_pose_file, scene_dir / "dataset_train.txt")
            test = report.attempt(read_pose_file, scene_dir / "dataset_test.txt")
            nvm = report.attempt(read_nvm, scene_dir / "reconstruction.nvm")
            if train is None or test is None or nvm is None:
                continue
            report.missing([scene_dir / n for n in [*train, *test] if resolve_image_name(scene_dir, n) is None], f"{scene} images")
            in_nvm = {_nvm_key(scene_dir, c.name) for c in nvm.cameras}
            lacking = [n for n in test if _nvm_key(scene_dir, n) not in in_nvm]
            if lacking:
                report.problem(f"{scene_dir / 'reconstruction.nvm'}: {len(lacking)} test image(s) have no camera "
                               f"(no intrinsics), e.g. {lacking[0]!r}")
            report.counts[f"{scene} map images"] = len(train)
            report.counts[f"{scene} queries"] = len(test)
            report.counts[f"{scene} NVM points"] = nvm.num_points
    return report


def _compare_poses(report: CheckReport, test_txt: Path, model: pycolmap.Reconstruction) -> None:
    """A note on how far dataset_test.txt's poses are from the hloc model's (same images)."""
    poses = report.attempt(read_pose_file, test_txt)
    if not poses:
        return
    errors = [pose_error(poses[im.name], im.cam_from_world()) for im in model.images.values() if im.name in poses]
    if errors:
        t, r = np.median(np.array(errors), axis=0)
        report.notes.append(f"{test_txt} vs empty_all over {len(errors)} images: median difference {t:.3f} m / {r:.3f} deg")


def _nvm_key(scene_dir: Path, name: str) -> str:
    """NVM and pose lists disagree on extensions (.jpg vs .png): compare resolved names."""
    return resolve_image_name(scene_dir, name) or name


def prepare_cambridge_scene(root: str | Path, scene: str, out_dir: str | Path, hloc_dir: str | Path | None = None) -> Path:
    """Prepare one scene (see module doc) in `out_dir`; returns its dataset.json. Images are
    referenced (root/scene), names as in the models. Raises FormatError/DatasetCheckError."""
    root = Path(root)
    check_cambridge(root, [scene], hloc_dir).raise_for_problems()
    scene_dir = root / scene
    prepared = (Path(hloc_dir) if hloc_dir else root / HLOC_FOLDER) / scene
    if prepared.is_dir():
        train, _ = rescale_to_images(read_model(prepared / "model_train"), scene_dir, prepared / "model_train")
        empty_all, _ = rescale_to_images(read_model(prepared / "empty_all"), scene_dir, prepared / "empty_all")
        queries, gt = [], {}
        for name in read_name_list(prepared / "list_query.txt", "hloc query list"):
            image = empty_all.find_image_with_name(name)
            queries.append(QueryEntry(name, pycolmap.Camera(image.camera.todict())))
            gt[name] = image.cam_from_world()
        model = train
    else:
        model, queries, gt = _from_nvm(scene_dir)
    return write_prepared(Path(out_dir), f"cambridge-{scene}", scene_dir, model, queries, gt)


def _from_nvm(scene_dir: Path) -> tuple[pycolmap.Reconstruction, list[QueryEntry], dict]:
    nvm_path = scene_dir / "reconstruction.nvm"
    nvm = read_nvm(nvm_path)
    train = {_nvm_key(scene_dir, n) for n in read_pose_file(scene_dir / "dataset_train.txt")}
    test = {_nvm_key(scene_dir, n): pose for n, pose in read_pose_file(scene_dir / "dataset_test.txt").items()}
    names = {c.name: _nvm_key(scene_dir, c.name) for c in nvm.cameras}
    sizes = read_image_sizes(scene_dir, set(names.values()) & (train | set(test)))
    by_name = {names[c.name]: c for c in nvm.cameras}
    queries = [QueryEntry(n, colmap_camera(by_name[n], *sizes[n])) for n in sorted(test)]
    keep = [k for k, c in enumerate(nvm.cameras) if names[c.name] in train]
    if not keep:
        raise FuseLocError(f"{nvm_path}: none of the training images of {scene_dir / 'dataset_train.txt'} is in the NVM")
    rec = nvm_to_reconstruction(subset_nvm(nvm, keep), lambda n: sizes[names[n]], rename=names.__getitem__, source=nvm_path)
    return rec, queries, dict(sorted(test.items()))


def prepare_cambridge(root: str | Path, out_dir: str | Path, scenes=None, hloc_dir: str | Path | None = None) -> list[Path]:
    """Prepare every scene (or `scenes`) as `out_dir/<scene>/dataset.json`; returns the paths."""
    root = Path(root)
    check_cambridge(root, scenes, hloc_dir).raise_for_problems()
    return [prepare_cambridge_scene(root, s, Path(out_dir) / s, hloc_dir) for s in _scene_dirs(root, scenes)]
