"""Ouster pcap decoder on a tiny frame encoded here (4 beams x 8 columns), exact and fuzzed."""

from __future__ import annotations

import json
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helios_lpr.io import ScanFormatError
from helios_lpr.io.ouster_pcap import load_ouster_pcap

ALTITUDES = [10.0, 3.0, -2.0, -9.5]
AZIMUTHS = [2.0, 0.7, -0.7, -2.0]
BEAM_ORIGIN_MM = 13.762
COLUMNS, PER_PACKET = 8, 4


def _metadata() -> dict:
    return {
        "beam_altitude_angles": ALTITUDES,
        "beam_azimuth_angles": AZIMUTHS,
        "lidar_origin_to_beam_origin_mm": BEAM_ORIGIN_MM,
        "lidar_to_sensor_transform": [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 38.195, 0, 0, 0, 1],
        "udp_port_lidar": 7502,
        "data_format": {
            "columns_per_frame": COLUMNS,
            "columns_per_packet": PER_PACKET,
            "pixels_per_column": 4,
            "udp_profile_lidar": "RNG19_RFL8_SIG16_NIR16",
        },
    }


def _lidar_payload(ranges_word: np.ndarray, first_column: int, frame_id: int) -> bytes:
    header = struct.pack("<HH", 1, frame_id) + b"\0" * 28
    blocks = b""
    for c in range(first_column, first_column + PER_PACKET):
        blocks += struct.pack("<QHH", 1000 * c, c, 1)  # status bit 0 = valid
        for b in range(4):
            blocks += struct.pack("<IBBHHH", int(ranges_word[b, c]), 7, 0, 300 + b, 5, 0)
    return header + blocks + b"\0" * 32


def _frame(payload: bytes, port: int) -> bytes:
    udp = struct.pack(">HHHH", 7502, port, 8 + len(payload), 0) + payload
    ip = (
        bytes([0x45, 0])
        + struct.pack(">H", 20 + len(udp))
        + b"\0\0\x40\x00"
        + bytes([64, 17])
        + b"\0" * 10
    )
    ether = b"\xff" * 12 + b"\x08\x00"
    frame = ether + ip + udp
    return struct.pack("<IIII", 0, 0, len(frame), len(frame)) + frame


def write_tiny_ouster(folder: Path, ranges_word: np.ndarray) -> tuple[Path, Path]:
    """(4, 8) u32 range words (low 19 bits = mm) -> (json, pcap) paths, plus one IMU packet."""
    json_path = folder / "tiny.json"
    json_path.write_text(json.dumps(_metadata()))
    records = [
        _frame(_lidar_payload(ranges_word, c, 42), 7502) for c in range(0, COLUMNS, PER_PACKET)
    ]
    records.insert(1, _frame(b"\0" * 48, 7503))
    pcap_path = folder / "tiny.pcap"
    pcap_path.write_bytes(
        struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1) + b"".join(records)
    )
    return json_path, pcap_path


def _expected_point(range_mm: int, beam: int, column: int) -> np.ndarray:
    n = BEAM_ORIGIN_MM / 1000
    r = range_mm / 1000
    enc = 2 * np.pi * (1 - column / COLUMNS)
    theta, phi = enc - np.radians(AZIMUTHS[beam]), np.radians(ALTITUDES[beam])
    lidar = np.array(
        [
            (r - n) * np.cos(theta) * np.cos(phi) + n * np.cos(enc),
            (r - n) * np.sin(theta) * np.cos(phi) + n * np.sin(enc),
            (r - n) * np.sin(phi),
        ]
    )
    return np.array([-lidar[0], -lidar[1], lidar[2] + 0.038195])


def test_tiny_frame_decodes_to_the_pixel_formula(tmp_path):
    ranges = np.zeros((4, COLUMNS), dtype=np.uint32)
    ranges[0, 0] = 12_345
    ranges[2, 5] = 200_000 | (0b101 << 19)  # upper bits are flags: masked off
    ranges[3, 7] = 2**19 - 1
    json_path, pcap_path = write_tiny_ouster(tmp_path, ranges)
    points = load_ouster_pcap(pcap_path, json_path)
    assert points.shape == (3, 4)
    expected = [
        _expected_point(12_345, 0, 0),
        _expected_point(200_000, 2, 5),
        _expected_point(2**19 - 1, 3, 7),
    ]
    np.testing.assert_allclose(points[:, :3], expected, atol=1e-4)
    np.testing.assert_allclose(points[:, 3], 1.0)  # signal 300+ -> clipped at 256 / 256


def test_wrong_frame_and_wrong_profile_raise(tmp_path):
    json_path, pcap_path = write_tiny_ouster(tmp_path, np.ones((4, COLUMNS), dtype=np.uint32))
    with pytest.raises(ScanFormatError, match="no packets of frame 7"):
        load_ouster_pcap(pcap_path, json_path, frame_id=7)
    meta = _metadata()
    meta["data_format"]["udp_profile_lidar"] = "LEGACY"
    json_path.write_text(json.dumps(meta))
    with pytest.raises(ScanFormatError, match="LEGACY is not supported"):
        load_ouster_pcap(pcap_path, json_path)
    pcap_path.write_bytes(b"\x0a\x0d\x0d\x0a" + b"\0" * 40)
    with pytest.raises(ScanFormatError, match="tiny.pcap: not a little-endian"):
        load_ouster_pcap(pcap_path, json_path)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ranges=st.lists(st.integers(0, 2**32 - 1), min_size=32, max_size=32),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=6),
    cut=st.integers(0, 3000),
)
def test_corrupted_pcap_gives_points_or_scan_format_error(ranges, flips, cut):
    with tempfile.TemporaryDirectory() as tmp:
        words = np.array(ranges, dtype=np.uint32).reshape(4, COLUMNS)
        json_path, pcap_path = write_tiny_ouster(Path(tmp), words)
        data = bytearray(pcap_path.read_bytes())
        for offset, value in flips:
            data[offset % len(data)] = value
        pcap_path.write_bytes(bytes(data[: max(len(data) - cut, 0)]))
        try:
            points = load_ouster_pcap(pcap_path, json_path)
        except ScanFormatError:
            return
        assert points.dtype == np.float32 and points.shape[1] == 4 and np.isfinite(points).all()
