"""Errors raised by FuseLoc. Each names what was wrong and, for files, where."""
from __future__ import annotations

from pathlib import Path


class FuseLocError(Exception):
    """Base class: every error FuseLoc raises on bad input derives from it."""


class FormatError(FuseLocError, ValueError):
    """A file does not follow its format. Carries the file and (1-based) line number."""

    def __init__(self, path: str | Path, line: int | None, message: str):
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class ImageReadError(FuseLocError, IOError):
    """An image file is missing, truncated or not an image."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        super().__init__(f"cannot read image {self.path}: {reason}")


class UnknownNameError(FuseLocError, KeyError):
    """A name (feature, matcher, camera model, preset...) is not in its registry."""

    def __init__(self, kind: str, name: str, known):
        self.kind, self.name = kind, name
        super().__init__(f"unknown {kind} {name!r}; known: {', '.join(sorted(known))}")

    def __str__(self) -> str:  # KeyError would quote the whole message
        return self.args[0]


class MissingDependencyError(FuseLocError, ImportError):
    """An optional package or weights file is missing; the message says what to install."""


class ShapeError(FuseLocError, ValueError):
    """An array has the wrong shape, dtype or dimension."""


class ConfigError(FuseLocError, ValueError):
    """A configuration value is out of its valid range (e.g. a negative threshold)."""
