"""Raw drives (HeLiPR, MulRan, NCLT) and ROS bags -> benchmark folders: undistortion, FOV crop,
keyframes, 8192 points (`helios prepare`). Sits between `io` and `overlap` in the import order."""

from __future__ import annotations

from helios_lpr.preparation.pipeline import (
    MARKER,
    PrepareOptions,
    ScanSource,
    SequenceReport,
    check_firing_times,
    prepare,
    prepare_points,
    prepare_scan,
    prepare_sequence,
    prepare_sources,
    read_timed_points,
)
from helios_lpr.preparation.sources import DATASETS, RawSource, discover
from helios_lpr.preparation.undistort import Trajectory, undistort

__all__ = [
    "DATASETS",
    "MARKER",
    "PrepareOptions",
    "RawSource",
    "ScanSource",
    "SequenceReport",
    "Trajectory",
    "discover",
    "check_firing_times",
    "prepare",
    "prepare_points",
    "prepare_scan",
    "prepare_sequence",
    "prepare_sources",
    "read_timed_points",
    "undistort",
]
