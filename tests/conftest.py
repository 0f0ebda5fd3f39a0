"""Shared fixtures. Real data lives in ../shared (present in CI); missing data fails, never skips."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FUSELOC_SHARED", ROOT.parent / "shared"))
STRECHA = SHARED / "data" / "strecha"
STRECHA_SCENES = ["fountain-P11", "entry-P10", "Herz-Jesus-P25"]

# Tests share two cores with Ray; keep torch from oversubscribing them.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def strecha_root() -> Path:
    if not (STRECHA / "README.md").is_file():
        pytest.fail(f"test data missing: {STRECHA} (set FUSELOC_SHARED to the shared folder)")
    return STRECHA


@pytest.fixture(scope="session")
def strecha_image(strecha_root) -> Path:
    """One real photograph (3072 x 2048)."""
    return strecha_root / "fountain-P11" / "images" / "0000.jpg"
