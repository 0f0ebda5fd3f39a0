"""Dataset manifests: one JSON file (`dataset.json`) that says where a dataset's parts are.

    {"format": "fuseloc-dataset", "version": 1, "name": "strecha-fountain-P11",
     "images": "../strecha", "model": "model", "queries": "queries.txt",
     "ground_truth": "ground_truth.txt", "world_offsets": {"Herz-Jesus-P25": [1000.0, 0.0, 0.0]}}

Paths are stored relative to the manifest's folder (so a dataset folder can be moved or mounted
elsewhere together with what it references) and are absolute after `resolve()`.
- images: root folder; image names in the model and the query list are relative to it.
- model: COLMAP model folder of the database (map) images.
- queries: hloc query list (optional). ground_truth: pose list of the queries (optional).
- world_offsets: {scene: [x, y, z]} translations added to each scene's original world frame
  when several scenes were merged into one map (empty when none was moved).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from ..core.errors import FormatError
from .atomic import write_text_atomic

MANIFEST_FORMAT = "fuseloc-dataset"
MANIFEST_VERSION = 1
MANIFEST_NAME = "dataset.json"
_PATH_KEYS = ("images", "model", "queries", "ground_truth")
_OPTIONAL_PATHS = ("queries", "ground_truth")


@dataclass(frozen=True)
class DatasetManifest:
    """Where a dataset's images, map model, query list and ground truth are.

    `source` is the manifest file it was loaded from (None when built in memory); relative
    paths are relative to its folder, or to the current directory when there is no source."""

    name: str
    images: Path
    model: Path
    queries: Path | None = None
    ground_truth: Path | None = None
    world_offsets: dict[str, tuple[float, float, float]] = field(default_factory=dict, hash=False)
    source: Path | None = field(default=None, compare=False)

    def resolve(self) -> "DatasetManifest":
        """A copy with every path absolute."""
        base = self.source.parent if self.source is not None else Path.cwd()

        def absolute(p: Path | None) -> Path | None:
            return None if p is None else Path(os.path.normpath(base / Path(p)))

        return replace(self, **{k: absolute(getattr(self, k)) for k in _PATH_KEYS})

    def check(self) -> "DatasetManifest":
        """Raise FormatError listing every referenced path that does not exist (naming the
        manifest file and the key); returns self when all are there."""
        from .colmap import detect_model_format  # noqa: PLC0415 (storage.colmap imports pycolmap)

        resolved = self.resolve()
        problems = []
        if not resolved.images.is_dir():
            problems.append(f"'images': folder {resolved.images} does not exist")
        try:
            detect_model_format(resolved.model)
        except FormatError as e:
            problems.append(f"'model': {e}")
        for key in _OPTIONAL_PATHS:
            p = getattr(resolved, key)
            if p is not None and not p.is_file():
                problems.append(f"{key!r}: file {p} does not exist")
        if problems:
            where = self.source if self.source is not None else Path(f"<dataset {self.name}>")
            raise FormatError(where, None, "dataset manifest references missing data: " + "; ".join(problems))
        return self


def save_manifest(m: DatasetManifest, path: str | Path) -> Path:
    """Write `m` as JSON at `path` (a file, or a folder that gets `dataset.json`), with paths
    relative to that file's folder. Returns the file path."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = path.parent.resolve()
    resolved = m.resolve()
    doc: dict = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "name": m.name}
    for key in _PATH_KEYS:
        p = getattr(resolved, key)
        doc[key] = None if p is None else Path(os.path.relpath(p, folder)).as_posix()
    doc["world_offsets"] = {k: [float(x) for x in v] for k, v in sorted(m.world_offsets.items())}
    return write_text_atomic(path, json.dumps(doc, indent=2) + "\n")


def load_manifest(path: str | Path) -> DatasetManifest:
    """Read a manifest (a file, or a folder holding `dataset.json`). Raises FormatError naming
    the file (and line for invalid JSON, key for wrong or missing values). Does not check that
    the referenced files exist: call `.check()`."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.is_file():
        raise FormatError(path, None, "dataset manifest: no such file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise FormatError(path, e.lineno, f"dataset manifest: invalid JSON ({e.msg})") from None
    except UnicodeDecodeError as e:
        raise FormatError(path, None, f"dataset manifest: not UTF-8 text ({e.reason})") from None
    if not isinstance(doc, dict):
        raise FormatError(path, None, "dataset manifest: expected a JSON object")
    if doc.get("format") != MANIFEST_FORMAT:
        raise FormatError(path, None, f"key 'format': expected {MANIFEST_FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != MANIFEST_VERSION:
        raise FormatError(path, None, f"key 'version': unsupported {doc.get('version')!r} (this FuseLoc reads {MANIFEST_VERSION})")
    known = {f.name for f in fields(DatasetManifest)} - {"source"} | {"format", "version"}
    unknown = sorted(set(doc) - known)
    if unknown:  # a typo like "ground_thruth" must not silently drop the ground truth
        raise FormatError(path, None, f"unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")

    def text(key: str, optional: bool = False) -> str | None:
        value = doc.get(key)
        if value is None and optional:
            return None
        if not isinstance(value, str) or not value:
            raise FormatError(path, None, f"key {key!r}: expected a non-empty string, got {value!r}")
        return value

    offsets = doc.get("world_offsets") or {}
    if not isinstance(offsets, dict) or not all(
            isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v) for v in offsets.values()):
        raise FormatError(path, None, f"key 'world_offsets': expected {{scene: [x, y, z]}}, got {offsets!r}")

    def as_path(key: str) -> Path | None:
        value = text(key, optional=key in _OPTIONAL_PATHS)
        return None if value is None else Path(value)

    return DatasetManifest(
        name=text("name"),
        images=as_path("images"),
        model=as_path("model"),
        queries=as_path("queries"),
        ground_truth=as_path("ground_truth"),
        world_offsets={k: tuple(float(x) for x in v) for k, v in offsets.items()},
        source=path.resolve(),
    )


def create_manifest(out: str | Path, model: str | Path, images: str | Path, queries: str | Path | None = None,
                    ground_truth: str | Path | None = None, name: str | None = None) -> Path:
    """Bring your own data: a COLMAP model (binary or text), its images folder, an hloc query
    list and optional ground truth (`name qw qx qy qz tx ty tz`) -> `out/dataset.json`, every
    path checked first (FormatError names each missing or malformed one) and stored relative to
    the manifest. Returns the manifest path."""
    from .poses import read_poses  # noqa: PLC0415
    from .queries import read_query_list  # noqa: PLC0415

    out = Path(out)
    manifest_path = out / MANIFEST_NAME if out.suffix != ".json" else out
    m = DatasetManifest(name=name or Path(model).resolve().parent.name, images=Path(images).resolve(),
                        model=Path(model).resolve(), queries=None if queries is None else Path(queries).resolve(),
                        ground_truth=None if ground_truth is None else Path(ground_truth).resolve())
    m.check()
    if m.queries is not None:
        names = {q.name for q in read_query_list(m.queries)}
        missing = sorted(n for n in names if not (m.images / n).is_file())
        if missing:
            raise FormatError(m.queries, None, f"{len(missing)} query image(s) not under {m.images}: {missing[:5]}")
        if m.ground_truth is not None:
            unknown = sorted(set(read_poses(m.ground_truth)) ^ names)
            if unknown:
                raise FormatError(m.ground_truth, None, f"ground truth and query list name different images: "
                                                        f"{unknown[:5]}")
    return save_manifest(m, manifest_path)

