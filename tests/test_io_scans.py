"""Scan readers on bytes written here: all formats, both Aeva layouts, NCLT > 64 m, bad files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from helios_lpr.io import (
    AEVA_LAST_25_BYTE_STAMP_NS,
    RECORD_DTYPES,
    ScanFormatError,
    count_non_finite,
    load_records,
    load_scan,
    resolve_format,
    write_records,
)

OLD = AEVA_LAST_25_BYTE_STAMP_NS
NEW = AEVA_LAST_25_BYTE_STAMP_NS + 1


def _write(path: Path, chunks: list[bytes]) -> Path:
    path.write_bytes(b"".join(chunks))
    return path


def test_record_sizes_match_the_protocol():
    sizes = {name: dtype.itemsize for name, dtype in RECORD_DTYPES.items()}
    assert sizes == {
        "ouster": 26,
        "velodyne": 22,
        "avia": 19,
        "aeva25": 25,
        "aeva29": 29,
        "kitti": 16,
        "mulran": 16,
        "benchmark": 16,
        "nclt": 8,
    }


def test_ouster_fields_and_intensity_mapping(tmp_path):
    rows = [
        struct.pack("<4fIHHH", 1.5, -2.0, 0.25, 128.0, 51_000, 300, 127, 9),
        struct.pack("<4fIHHH", 3.0, 4.0, -1.0, 1000.0, 99_000_000, 7, 0, 1),
    ]
    path = _write(tmp_path / "o.bin", rows)
    records = load_records(path, "Ouster")
    assert records["t"].tolist() == [51_000, 99_000_000] and records["ring"].tolist() == [127, 0]
    assert records["reflectivity"].tolist() == [300, 7] and records["ambient"].tolist() == [9, 1]
    points = load_scan(path, "ouster")
    np.testing.assert_allclose(points, [[1.5, -2.0, 0.25, 0.5], [3.0, 4.0, -1.0, 1.0]])
    assert points.dtype == np.float32


def test_velodyne_fields(tmp_path):
    path = _write(tmp_path / "v.bin", [struct.pack("<4fHf", 1.0, 2.0, 3.0, 64.0, 15, 0.0987)])
    records = load_records(path, "velodyne")
    assert records["ring"][0] == 15 and records["time"][0] == pytest.approx(0.0987)
    np.testing.assert_allclose(load_scan(path, "Velodyne"), [[1, 2, 3, 0.25]])


def test_avia_fields_and_reflectivity(tmp_path):
    path = _write(
        tmp_path / "a.bin", [struct.pack("<3fBBBI", 10.0, -1.0, 2.0, 255, 0x10, 5, 99_840_000)]
    )
    records = load_records(path, "livox")
    assert (records["tag"][0], records["line"][0], records["offset_time"][0]) == (
        0x10,
        5,
        99_840_000,
    )
    np.testing.assert_allclose(load_scan(path, "avia"), [[10, -1, 2, 255 / 256]])


def _aeva_row(intensity: float | None) -> bytes:
    row = struct.pack("<5fiB", 20.0, 1.0, -0.5, 64.0, -0.3, -7_290_000, 63)
    return row + (struct.pack("<f", intensity) if intensity is not None else b"")


@pytest.mark.parametrize("n", [1, 29])  # 29 records of 25 bytes = 25 records of 29 bytes
def test_old_25_byte_aeva_is_chosen_by_the_file_stamp(tmp_path, n):
    path = _write(tmp_path / f"{OLD}.bin", [_aeva_row(None)] * n)
    assert resolve_format(path, "aeva") == "aeva25"
    records = load_records(path, "aeva")
    assert len(records) == n and records.dtype == RECORD_DTYPES["aeva25"]
    assert records["time_offset_ns"][0] == -7_290_000 and records["line_index"][0] == 63
    assert records["velocity"][0] == pytest.approx(-0.3)
    np.testing.assert_allclose(load_scan(path, "aeva")[0], [20.0, 1.0, -0.5, 0.25])


@pytest.mark.parametrize("n", [1, 25])
def test_new_29_byte_aeva_is_chosen_by_the_file_stamp(tmp_path, n):
    path = _write(tmp_path / f"{NEW}.bin", [_aeva_row(-60.5)] * n)
    records = load_records(path, "Aeva")
    assert len(records) == n and records["intensity"][0] == pytest.approx(-60.5)
    np.testing.assert_allclose(load_scan(path, "aeva")[0], [20.0, 1.0, -0.5, 0.25])


def test_aeva_size_must_fit_the_stamped_layout(tmp_path):
    path = _write(tmp_path / f"{NEW}.bin", [_aeva_row(None)] * 2)  # 50 bytes, 29-byte stamp
    with pytest.raises(ScanFormatError, match=r"50 bytes is not a whole number of 29-byte Aeva"):
        load_scan(path, "aeva")
    assert len(load_scan(path, "aeva25")) == 2  # the explicit layout overrides the stamp


def test_aeva_without_a_stamp_goes_by_size_or_asks(tmp_path):
    assert resolve_format(_write(tmp_path / "a.bin", [_aeva_row(None)] * 3), "aeva") == "aeva25"
    assert resolve_format(_write(tmp_path / "b.bin", [_aeva_row(1.0)] * 3), "aeva") == "aeva29"
    both = _write(tmp_path / "c.bin", [_aeva_row(None)] * 29)
    with pytest.raises(ScanFormatError, match="fits both"):
        load_scan(both, "aeva")
    neither = _write(tmp_path / "d.bin", [b"\0" * 31])
    with pytest.raises(ScanFormatError, match="fits neither"):
        load_scan(neither, "aeva")


def test_kitti_reflectance_is_kept(tmp_path):
    path = _write(tmp_path / "000000.bin", [struct.pack("<4f", 5.0, 6.0, -1.7, 0.37)])
    np.testing.assert_allclose(load_scan(path, "kitti"), [[5.0, 6.0, -1.7, 0.37]], rtol=1e-6)


def test_mulran_drops_only_all_zero_returns(tmp_path):
    rows = [
        struct.pack("<4f", 0, 0, 0, 0),
        struct.pack("<4f", 1, 0, 0, 512),
        struct.pack("<4f", 0, 0, 0, 33),
        struct.pack("<4f", 0, 0, 2.5, 128),
    ]
    points = load_scan(_write(tmp_path / "m.bin", rows), "mulran")
    np.testing.assert_allclose(points, [[1, 0, 0, 1.0], [0, 0, 2.5, 0.5]])


def test_nclt_is_unsigned_scaled_and_turned_z_up(tmp_path):
    # raw 32000 -> +60 m; 40000 -> +100 m; 65535 -> +227.675 m (signed int16 would make these
    # negative)
    rows = [
        struct.pack("<3HBB", 32000, 40000, 65535, 200, 7),
        struct.pack("<3HBB", 0, 20000, 20000, 0, 31),
    ]
    points = load_scan(_write(tmp_path / "1326030975726043.bin", rows), "nclt")
    np.testing.assert_allclose(points[0], [60.0, -100.0, -227.675, 200 / 256], rtol=1e-6)
    np.testing.assert_allclose(points[1], [-100.0, 0.0, 0.0, 0.0], atol=1e-5)
    assert load_records(tmp_path / "1326030975726043.bin", "nclt")["laser_id"].tolist() == [7, 31]


def test_benchmark_scan_comes_back_in_metres(tmp_path):
    scan = np.zeros((8192, 4), np.float32)
    scan[0] = [0.5, -0.25, 0.01, 0.75]
    scan.tofile(tmp_path / "s.bin")
    points = load_scan(tmp_path / "s.bin", "benchmark")
    np.testing.assert_allclose(points[0], [50, -25, 1, 0.75], rtol=1e-6)
    scan[:100].tofile(tmp_path / "short.bin")
    with pytest.raises(ScanFormatError, match=r"short.bin: benchmark scans hold 8192 .* found 100"):
        load_scan(tmp_path / "short.bin", "benchmark")
    assert len(load_scan(tmp_path / "short.bin", "benchmark", benchmark_points=None)) == 100


@pytest.mark.parametrize("fmt", ["ouster", "velodyne", "avia", "aeva25", "aeva29", "kitti", "nclt"])
def test_truncated_file_names_file_record_size_and_bytes(tmp_path, fmt):
    size = RECORD_DTYPES[fmt].itemsize
    path = _write(tmp_path / "cut.bin", [b"\x01" * (3 * size + 5)])
    with pytest.raises(ScanFormatError) as info:
        load_scan(path, fmt)
    message = str(info.value)
    assert "cut.bin" in message and f"{size}-byte" in message and f"{3 * size + 5} bytes" in message


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(ScanFormatError, match="no such file"):
        load_scan(tmp_path / "nope.bin", "kitti")
    with pytest.raises(ValueError, match="unknown scan format 'lidar'"):
        load_scan(tmp_path / "nope.bin", "lidar")


def test_non_finite_records_are_dropped_and_counted(tmp_path):
    rows = [
        struct.pack("<4f", 1, 2, 3, 0.5),
        struct.pack("<4f", np.nan, 0, 0, 0.1),
        struct.pack("<4f", 0, np.inf, 0, 0.1),
        struct.pack("<4f", 4, 5, 6, np.nan),
    ]
    path = _write(tmp_path / "k.bin", rows)
    points = load_scan(path, "kitti")
    np.testing.assert_allclose(points, [[1, 2, 3, 0.5]])
    assert count_non_finite(path, "kitti") == 3


def test_empty_file_is_an_empty_scan(tmp_path):
    path = _write(tmp_path / "e.bin", [])
    for fmt in ("ouster", "avia", "aeva", "nclt", "mulran"):
        assert load_scan(path, fmt).shape == (0, 4)


@pytest.mark.parametrize("fmt", ["ouster", "velodyne", "avia", "aeva25", "aeva29", "kitti", "nclt"])
def test_write_records_round_trips(tmp_path, fmt, rng):
    dtype = RECORD_DTYPES[fmt]
    records = np.zeros(50, dtype=dtype)
    for name in dtype.names:
        kind = dtype[name]
        if kind.kind == "f":
            records[name] = rng.normal(size=50) * 30
        else:
            info = np.iinfo(kind)
            records[name] = rng.integers(max(info.min, -(2**31)), min(info.max, 2**31 - 1), size=50)
    path = write_records(tmp_path / "r.bin", records, fmt)
    assert path.stat().st_size == 50 * dtype.itemsize
    back = load_records(path, fmt)
    for name in dtype.names:
        np.testing.assert_array_equal(back[name], records[name])


def test_write_records_aeva_layout_follows_fields_and_stamp(tmp_path):
    new = np.zeros(3, RECORD_DTYPES["aeva29"])
    old = np.zeros(3, RECORD_DTYPES["aeva25"])
    assert write_records(tmp_path / f"{NEW}.bin", new, "aeva").stat().st_size == 87
    assert write_records(tmp_path / f"{OLD}.bin", old, "aeva").stat().st_size == 75
    with pytest.raises(ValueError, match="would be read as the other Aeva layout"):
        write_records(tmp_path / f"{OLD + 0}.bin", new, "aeva")
    with pytest.raises(ValueError, match="lack the avia fields"):
        write_records(tmp_path / "x.bin", old, "avia")


def test_contract_format_names_are_accepted():
    from helios_lpr.io.records import canonical_format

    for sensor in ("ouster", "velodyne", "avia", "aeva"):
        assert canonical_format(f"helipr-{sensor}") == sensor
