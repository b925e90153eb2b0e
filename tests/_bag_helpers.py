"""Bags for the tests: raw HeLiPR records drawn from a seeded generator, written in a driver layout
with rosbags' writers (through `io.bag_writer`)."""

from __future__ import annotations

import numpy as np

from helios_lpr.io.bag_export import LIVOX_CUSTOM, driver_records, random_raw_records
from helios_lpr.io.bag_writer import BagWriter
from helios_lpr.io.records import TIME_FIELDS

STAMP_NS = 1_690_000_000_123_456_789


def raw_records(fmt: str, rng: np.random.Generator, n: int = 700) -> np.ndarray:
    """Raw HeLiPR records with integer-valued intensities and times within one 100 ms sweep."""
    return random_raw_records(fmt, n, rng)


def write_cloud(
    bag: BagWriter, topic: str, records, fmt: str, layout: str, stamp: int, frame: str = ""
) -> None:
    packed = driver_records(records, fmt, layout, stamp)
    if layout == LIVOX_CUSTOM:
        field, scale = TIME_FIELDS[fmt]
        first = int(np.round(records[field].min() * scale * 1e9))
        bag.livox_custom(topic, stamp, frame or "livox_frame", stamp + first, packed)
    else:
        bag.pointcloud2(topic, stamp, frame or f"{layout}_frame", packed)
