"""Property tests: random bytes and sizes give a valid array or ScanFormatError, never NaN."""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helios_lpr.io import AEVA_LAST_25_BYTE_STAMP_NS, ScanFormatError, load_scan, load_sequence
from helios_lpr.io.pickles import load_pickle

READ_FORMATS = [
    "ouster",
    "velodyne",
    "avia",
    "aeva",
    "aeva25",
    "aeva29",
    "kitti",
    "mulran",
    "nclt",
    "benchmark",
]
NAMES = ["scan.bin", f"{AEVA_LAST_25_BYTE_STAMP_NS}.bin", f"{AEVA_LAST_25_BYTE_STAMP_NS + 1}.bin"]
FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Sizes near whole numbers of every record size, plus anything up to a few hundred bytes.
record_multiple = st.sampled_from([8, 16, 19, 22, 25, 26, 29]).flatmap(
    lambda size: st.integers(0, 40).map(lambda n: n * size)
)
payload = st.one_of(
    st.binary(max_size=600),
    record_multiple.flatmap(lambda n: st.binary(min_size=n, max_size=n)),
    # float32 NaN/inf patterns are rare in random bytes: mix them in on purpose
    st.lists(st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e38, -3.5, 250.0]), max_size=120).map(
        lambda values: struct.pack(f"<{len(values)}f", *values)
    ),
)


def _check_scan(points: np.ndarray) -> None:
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
    assert np.isfinite(points).all()
    assert (points[:, 3] >= 0).all() and (points[:, 3] <= 1).all()


@FUZZ
@given(data=payload, fmt=st.sampled_from(READ_FORMATS), name=st.sampled_from(NAMES))
def test_every_reader_returns_a_finite_scan_or_scan_format_error(data, fmt, name):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(data)
        try:
            points = load_scan(path, fmt, benchmark_points=None if len(data) % 2 else 8192)
        except ScanFormatError as error:
            assert name in str(error)
            return
        _check_scan(points)


@FUZZ
@given(data=st.binary(max_size=300))
def test_restricted_unpickler_only_raises_value_errors(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.pickle"
        path.write_bytes(data)
        try:
            load_pickle(path)
        except ValueError:
            pass


@FUZZ
@given(text=st.text(alphabet="timestampxy,.-0123456789e\n ", max_size=200))
def test_trajectory_parser_only_raises_value_errors(text):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "Town01-Aeva"
        folder.mkdir()
        (folder / "trajectory.csv").write_text(text)
        try:
            seq = load_sequence(folder, check_files=False)
        except ValueError:
            return
        assert seq.timestamps_ns.dtype == np.int64 and np.all(np.diff(seq.timestamps_ns) > 0)
        assert np.isfinite(seq.positions_m).all()
