"""Reading whitespace-separated text formats with errors that name the file and line.

Query lists, pose lists and Strecha `.camera` files are all "one record per line, fields
separated by whitespace"; this module is the one place that opens them, skips blank lines and
`#` comments, and turns bad numbers into FormatError(path, line, ...).
"""
from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

from ..core.errors import FormatError


def read_lines(path: str | Path, what: str, skip_comments: bool = True) -> list[tuple[int, list[str]]]:
    """All records of a text file as (1-based line number, fields), blank lines (and `#`
    comment lines unless `skip_comments` is False) left out. `what` names the format in errors.

    Raises FormatError when the file is missing, unreadable or not UTF-8 text."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, f"{what}: no such file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise FormatError(path, None, f"{what}: not UTF-8 text ({e.reason})") from None
    except OSError as e:
        raise FormatError(path, None, f"{what}: cannot read ({e.strerror or e})") from None
    return list(_records(text, skip_comments))


def _records(text: str, skip_comments: bool) -> Iterator[tuple[int, list[str]]]:
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or (skip_comments and stripped.startswith("#")):
            continue
        yield number, stripped.split()


def parse_float(path: Path, line: int, token: str, field: str) -> float:
    """A finite float, or FormatError naming the field (NaN and inf are never valid here)."""
    try:
        value = float(token)
    except ValueError:
        raise FormatError(path, line, f"{field}: {token!r} is not a number") from None
    if not math.isfinite(value):
        raise FormatError(path, line, f"{field}: {token!r} is not finite")
    return value


def parse_floats(path: Path, line: int, tokens: list[str], field: str) -> list[float]:
    """Finite floats from tokens; the error names the field and the value's position."""
    return [parse_float(path, line, t, f"{field}[{k}]") for k, t in enumerate(tokens)]


def parse_positive_int(path: Path, line: int, token: str, field: str) -> int:
    """A strictly positive integer (image sizes), or FormatError."""
    try:
        value = int(token)
    except ValueError:
        raise FormatError(path, line, f"{field}: {token!r} is not an integer") from None
    if value <= 0:
        raise FormatError(path, line, f"{field}: {value} is not positive")
    return value


def format_float(value: float) -> str:
    """Shortest text that reads back as exactly the same float (full precision)."""
    return repr(float(value))
