"""Scan readers and writers, sequences, preprocessing to the benchmark layout, poses, pickles, pcap."""

from __future__ import annotations

from helios_lpr.io.benchmark import select_keyframes, write_scan, write_sequence
from helios_lpr.io.errors import ScanFormatError
from helios_lpr.io.preprocess import (
    crop_range,
    downsample_to_size,
    normalize_intensity,
    to_benchmark,
)
from helios_lpr.io.records import (
    AEVA_LAST_25_BYTE_STAMP_NS,
    FORMATS,
    RECORD_DTYPES,
    load_records,
    resolve_format,
    write_records,
)
from helios_lpr.io.scans import count_non_finite, load_scan
from helios_lpr.io.sequences import list_places, list_sequences, load_location, load_sequence

__all__ = [
    "AEVA_LAST_25_BYTE_STAMP_NS",
    "FORMATS",
    "RECORD_DTYPES",
    "ScanFormatError",
    "count_non_finite",
    "crop_range",
    "downsample_to_size",
    "list_places",
    "list_sequences",
    "load_location",
    "load_records",
    "load_scan",
    "load_sequence",
    "normalize_intensity",
    "resolve_format",
    "select_keyframes",
    "to_benchmark",
    "write_records",
    "write_scan",
    "write_sequence",
]
