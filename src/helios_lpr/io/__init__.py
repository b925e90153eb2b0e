"""Scan readers and writers, sequences, benchmark preprocessing, poses, pickles, Ouster pcap."""

from __future__ import annotations

from helios_lpr.io.benchmark import select_keyframes, write_scan, write_sequence
from helios_lpr.io.errors import ScanFormatError
from helios_lpr.io.ouster_pcap import load_ouster_pcap
from helios_lpr.io.pickles import UnsafePickleError, load_pickle, safe_load_pickle
from helios_lpr.io.poses import (
    load_helipr_gt,
    load_kitti_poses,
    load_mulran_poses,
    match_poses,
    nearest_poses,
)
from helios_lpr.io.preprocess import (
    crop_livox_fov,
    crop_range,
    downsample_to_size,
    normalize_intensity,
    to_benchmark,
)
from helios_lpr.io.raw import RawSequence, load_raw_sequence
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
    "RawSequence",
    "ScanFormatError",
    "UnsafePickleError",
    "count_non_finite",
    "crop_livox_fov",
    "crop_range",
    "downsample_to_size",
    "list_places",
    "list_sequences",
    "load_helipr_gt",
    "load_kitti_poses",
    "load_location",
    "load_mulran_poses",
    "load_ouster_pcap",
    "load_pickle",
    "load_raw_sequence",
    "load_records",
    "load_scan",
    "load_sequence",
    "match_poses",
    "nearest_poses",
    "normalize_intensity",
    "resolve_format",
    "safe_load_pickle",
    "select_keyframes",
    "to_benchmark",
    "write_records",
    "write_scan",
    "write_sequence",
]
