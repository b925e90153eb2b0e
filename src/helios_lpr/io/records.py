"""Packed little-endian record layouts of every scan format, as NumPy structured dtypes.

Layouts (PROTOCOL.md 2.1 and 3):

| format | bytes | fields |
|---|---|---|
| ouster (HeLiPR OS2-128) | 26 | x, y, z, intensity f32; t u32 ns; reflectivity, ring, ambient u16 |
| velodyne (HeLiPR VLP-16) | 22 | x, y, z, intensity f32; ring u16; time f32 (s from scan start) |
| avia (HeLiPR Livox Avia) | 19 | x, y, z f32; reflectivity, tag, line u8; offset_time u32 (ns) |
| aeva25 (Aeva, stamp <= 1691936557946849179) | 25 | x, y, z, reflectivity, velocity f32; |
|  |  | time_offset_ns i32; line_index u8 |
| aeva29 (HeLiPR Aeva, later stamps) | 29 | the 25-byte layout, then intensity f32 |
| kitti, mulran, benchmark | 16 | x, y, z, intensity f32 |
| nclt (velodyne_sync) | 8 | x, y, z u16 (raw; metres = raw x 0.005 - 100); intensity, laser_id u8 |

``aeva`` (no size) picks aeva25 or aeva29 per file: from the file-name stamp when the name is a
19-digit nanosecond stamp (the size must then fit that layout), otherwise from the size (a size that
fits both, or neither, raises; pass ``aeva25``/``aeva29`` to decide).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from helios_lpr.io.errors import ScanFormatError

AEVA_LAST_25_BYTE_STAMP_NS = (
    1691936557946849179  # firmware change: later Aeva files carry intensity
)

_F4, _U4, _I4, _U2, _U1 = "<f4", "<u4", "<i4", "<u2", "u1"
_XYZI = [("x", _F4), ("y", _F4), ("z", _F4), ("intensity", _F4)]
_AEVA25 = [
    ("x", _F4),
    ("y", _F4),
    ("z", _F4),
    ("reflectivity", _F4),
    ("velocity", _F4),
    ("time_offset_ns", _I4),
    ("line_index", _U1),
]

RECORD_DTYPES: dict[str, np.dtype] = {
    "ouster": np.dtype(
        _XYZI + [("t", _U4), ("reflectivity", _U2), ("ring", _U2), ("ambient", _U2)]
    ),
    "velodyne": np.dtype(_XYZI + [("ring", _U2), ("time", _F4)]),
    "avia": np.dtype(
        [
            ("x", _F4),
            ("y", _F4),
            ("z", _F4),
            ("reflectivity", _U1),
            ("tag", _U1),
            ("line", _U1),
            ("offset_time", _U4),
        ]
    ),
    "aeva25": np.dtype(_AEVA25),
    "aeva29": np.dtype(_AEVA25 + [("intensity", _F4)]),
    "kitti": np.dtype(_XYZI),
    "mulran": np.dtype(_XYZI),
    "benchmark": np.dtype(_XYZI),
    "nclt": np.dtype([("x", _U2), ("y", _U2), ("z", _U2), ("intensity", _U1), ("laser_id", _U1)]),
}

# firing time of each record after the frame stamp: field and its scale to seconds
TIME_FIELDS = {
    "ouster": ("t", 1e-9),
    "velodyne": ("time", 1.0),
    "avia": ("offset_time", 1e-9),
    "aeva25": ("time_offset_ns", 1e-9),
    "aeva29": ("time_offset_ns", 1e-9),
}

ALIASES = {
    # The names of the public contract (CONTRACT.md): raw HeLiPR records per sensor.
    "helipr-ouster": "ouster",
    "helipr-velodyne": "velodyne",
    "helipr-avia": "avia",
    "helipr-aeva": "aeva",
    "livox": "avia",
    "os2": "ouster",
    "vlp16": "velodyne",
    "hdl64": "kitti",
    "os1": "mulran",
    "hdl32": "nclt",
    "helipr": "benchmark",
}
FORMATS: tuple[str, ...] = (*RECORD_DTYPES, "aeva")

_STAMP_RE = re.compile(r"^\d{19}$")


def canonical_format(fmt: str) -> str:
    """Lower-cased format name, aliases resolved (``Avia`` -> ``avia``, ``livox`` -> ``avia``)."""
    name = str(fmt).strip().lower()
    name = ALIASES.get(name, name)
    if name not in FORMATS:
        raise ValueError(
            f"unknown scan format {fmt!r}; known: {', '.join(FORMATS)} (aliases: {sorted(ALIASES)})"
        )
    return name


def name_stamp_ns(path: str | Path) -> int | None:
    """The nanosecond stamp of a ``<19 digits>.bin`` file name, or None for other names."""
    stem = Path(path).stem
    return int(stem) if _STAMP_RE.match(stem) else None


def aeva_layout_for(path: str | Path, size_bytes: int) -> str:
    """``aeva25`` or ``aeva29`` for an Aeva file: name stamp first, size as check or fallback."""
    stamp = name_stamp_ns(path)
    if stamp is not None:
        layout = "aeva25" if stamp <= AEVA_LAST_25_BYTE_STAMP_NS else "aeva29"
        record = RECORD_DTYPES[layout].itemsize
        if size_bytes % record:
            raise ScanFormatError(
                f"{path}: {size_bytes} bytes is not a whole number of {record}-byte Aeva records "
                f"(layout from the file-name stamp {stamp} vs {AEVA_LAST_25_BYTE_STAMP_NS}; "
                f"{size_bytes % record} bytes left over); pass fmt='aeva25' or 'aeva29' to override"
            )
        return layout
    fits = [name for name in ("aeva25", "aeva29") if size_bytes % RECORD_DTYPES[name].itemsize == 0]
    if size_bytes == 0:
        return "aeva29"  # empty: both read as zero records
    if len(fits) == 1:
        return fits[0]
    found = "fits both" if fits else "fits neither"
    raise ScanFormatError(
        f"{path}: {size_bytes} bytes {found} the 25-byte and the 29-byte Aeva records and the "
        f"name is not a nanosecond stamp; pass fmt='aeva25' or 'aeva29'"
    )


def resolve_format(path: str | Path, fmt: str, size_bytes: int | None = None) -> str:
    """The concrete record layout (a key of RECORD_DTYPES) for reading ``path`` as ``fmt``."""
    try:
        name = canonical_format(fmt)
    except ValueError as exc:
        raise ScanFormatError(f"{path}: {exc}") from None
    if name != "aeva":
        return name
    return aeva_layout_for(path, _file_size(path) if size_bytes is None else size_bytes)


def load_records(path: str | Path, fmt: str) -> np.ndarray:
    """All records of a scan file, raw, as a structured array of ``RECORD_DTYPES[layout]``.

    Raises ScanFormatError naming the file when it is missing, unreadable or not a whole number of
    records (the message gives the record size, the byte count and the remainder).
    """
    path = Path(path)
    size = _file_size(path)
    layout = resolve_format(path, fmt, size)
    dtype = RECORD_DTYPES[layout]
    if size % dtype.itemsize:
        raise ScanFormatError(
            f"{path}: {size} bytes is not a whole number of {dtype.itemsize}-byte {layout} records "
            f"({size // dtype.itemsize} records and {size % dtype.itemsize} bytes left over: "
            f"truncated or another format?)"
        )
    try:
        records = np.fromfile(path, dtype=dtype, count=size // dtype.itemsize)
    except OSError as error:
        raise ScanFormatError(f"{path}: cannot read ({error})") from None
    if len(records) != size // dtype.itemsize:
        raise ScanFormatError(f"{path}: file shrank while reading ({len(records)} records read)")
    return records


def write_records(path: str | Path, records: np.ndarray, fmt: str) -> Path:
    """Write a structured array in the packed layout of ``fmt`` (fields matched by name, cast to the
    layout's types). ``aeva`` writes 29-byte records when ``records`` has an ``intensity`` field,
    else 25; a 19-digit stamp file name must agree with that choice so ``load_records(path,
    "aeva")`` reads it back.
    """
    path = Path(path)
    name = canonical_format(fmt)
    fields = records.dtype.names or ()
    if name == "aeva":
        name = "aeva29" if "intensity" in fields else "aeva25"
        stamp = name_stamp_ns(path)
        if stamp is not None and (stamp <= AEVA_LAST_25_BYTE_STAMP_NS) != (name == "aeva25"):
            raise ValueError(
                f"{path}: a {name} file with stamp {stamp} would be read as the other Aeva layout "
                f"(threshold {AEVA_LAST_25_BYTE_STAMP_NS})"
            )
    dtype = RECORD_DTYPES[name]
    missing = [field for field in dtype.names if field not in fields]
    if missing:
        raise ValueError(f"{path}: records lack the {name} fields {missing} (have {list(fields)})")
    packed = np.empty(len(records), dtype=dtype)
    for field in dtype.names:
        packed[field] = records[field]
    from helios_lpr.atomic import atomic_path

    with atomic_path(path) as tmp:
        packed.tofile(tmp)
    return path


def _file_size(path: str | Path) -> int:
    path = Path(path)
    try:
        if not path.is_file():
            raise ScanFormatError(f"{path}: no such file (or not a regular file)")
        return os.path.getsize(path)
    except OSError as error:
        raise ScanFormatError(f"{path}: cannot read ({error})") from None
