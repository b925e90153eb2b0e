"""Small CSV / whitespace tables: header checks, exact int64 stamps, errors that name the file."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ANY_DELIMITER = "any"  # commas and/or whitespace


def read_table(path: Path, delimiter: str | None = ",") -> tuple[list[str], np.ndarray]:
    """Read a text table -> (header cells, (R, C) array of str cells); blank lines are skipped.

    ``delimiter=None`` splits on whitespace, ``"any"`` on commas and whitespace. Raises ValueError
    naming the file for a missing file, an empty file or rows whose length differs from the
    header's.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    lines = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip()]
    if not lines:
        raise ValueError(f"{path}: empty file")
    rows = [(number, _split(line, delimiter)) for number, line in lines]
    width = len(rows[0][1])
    for number, cells in rows:
        if len(cells) != width:
            raise ValueError(f"{path}, line {number}: {len(cells)} values, expected {width}")
    header = rows[0][1]
    body = np.array([cells for _, cells in rows[1:]], dtype=str).reshape(-1, width)  # (R, C)
    return header, body


def read_numeric_rows(path: Path, n_columns: int, delimiter: str | None = None) -> np.ndarray:
    """Headerless numeric table (``t x y z ...`` files) -> (R, n_columns) array of str cells.

    A first line that does not start with a number is taken as a header and skipped.
    """
    path = Path(path)
    header, body = read_table(path, delimiter)
    if _is_number(header[0]):
        body = np.concatenate([np.array([header], dtype=str), body], axis=0)
    if body.shape[1] != n_columns:
        raise ValueError(f"{path}: {body.shape[1]} columns, expected {n_columns}")
    return body


def column(path: Path, header: list[str], body: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """The str cells of the first of ``names`` present in ``header`` (case-insensitive)."""
    lowered = [cell.strip().lower() for cell in header]
    for name in names:
        if name in lowered:
            return body[:, lowered.index(name)]
    raise ValueError(f"{Path(path)}: no column {' or '.join(names)} in header {header}")


def parse_int64(path: Path, cells: np.ndarray, what: str = "timestamp") -> np.ndarray:
    """str cells -> int64, exactly (19-digit nanosecond stamps do not survive float64)."""
    try:
        return np.array([int(cell) for cell in cells], dtype=np.int64)
    except (ValueError, OverflowError):
        bad = next(c for c in cells if not _is_int(c))
        raise ValueError(f"{Path(path)}: {what} {bad!r} is not an integer") from None


def parse_float(path: Path, cells: np.ndarray, what: str = "value") -> np.ndarray:
    """str cells -> finite float64; NaN/inf or text raise, naming the file."""
    try:
        values = cells.astype(np.float64)
    except ValueError:
        bad = next(c for c in cells.reshape(-1) if not _is_number(c))
        raise ValueError(f"{Path(path)}: {what} {bad!r} is not a number") from None
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{Path(path)}: non-finite {what}")
    return values


def _split(line: str, delimiter: str | None) -> list[str]:
    if delimiter == ANY_DELIMITER:
        return re.split(r"[,\s]+", line.strip())
    return [cell.strip() for cell in line.strip().split(delimiter)]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _is_int(text: str) -> bool:
    try:
        value = int(text)
    except ValueError:
        return False
    return -(2**63) <= value < 2**63
