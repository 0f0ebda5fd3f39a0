"""Benchmark dataset adapters: check a download, prepare it as FuseLoc datasets.

    check_dataset("aachen", root)          -> CheckReport (problems + counts; never raises on data)
    prepare_dataset("cmu", root, out_dir)  -> [dataset.json paths] (one per scene / slice)

Each module documents its dataset's expected folder structure and conventions.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ...core.errors import UnknownNameError
from .common import CheckReport, DatasetCheckError


def _registry() -> dict[str, tuple[Callable[..., CheckReport], Callable[..., list[Path]]]]:
    from . import aachen, cambridge, cmu, robotcar  # noqa: PLC0415 (pycolmap-heavy)

    return {
        "cambridge": (cambridge.check_cambridge, cambridge.prepare_cambridge),
        "aachen": (aachen.check_aachen, lambda root, out, **kw: [aachen.prepare_aachen(root, out, **kw)]),
        "robotcar": (robotcar.check_robotcar, lambda root, out, **kw: [robotcar.prepare_robotcar(root, out, **kw)]),
        "cmu": (cmu.check_cmu, cmu.prepare_cmu),
    }


DATASET_NAMES = ("cambridge", "aachen", "robotcar", "cmu")


def _get(name: str):
    registry = _registry()
    if name not in registry:
        raise UnknownNameError("dataset", name, registry)
    return registry[name]


def check_dataset(name: str, root: str | Path, **options) -> CheckReport:
    """Inspect a download of benchmark `name` (cambridge, aachen, robotcar, cmu)."""
    return _get(name)[0](Path(root), **options)


def prepare_dataset(name: str, root: str | Path, out_dir: str | Path, **options) -> list[Path]:
    """Prepare benchmark `name` from `root` into `out_dir`; returns the dataset.json paths.
    Raises DatasetCheckError listing every problem before any work is done."""
    return _get(name)[1](Path(root), Path(out_dir), **options)


__all__ = ["DATASET_NAMES", "CheckReport", "DatasetCheckError", "check_dataset", "prepare_dataset"]
