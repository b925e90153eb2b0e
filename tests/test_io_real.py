"""Readers on the real sample files of ../shared/data/real (skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from helios_lpr.geometry import cartesian_to_spherical, transform_points
from helios_lpr.io import load_records, load_scan
from helios_lpr.io.ouster_pcap import (
    decode_packets,
    load_ouster_pcap,
    pixels_to_points,
    read_metadata,
    udp_payloads,
)
from helios_lpr.sensors.extrinsics import sensor_to_sensor

FRAMES = ["000000", "000001"]
OUSTER = "ouster/OS-2-128-U1_v2.3.0_1024x10"


@pytest.mark.parametrize("frame", FRAMES)
def test_avia_gives_one_point_per_19_bytes_inside_its_fov(real_file, frame):
    path = real_file(f"helipr_avia/{frame}.bin")
    points = load_scan(path, "avia")
    assert len(points) == path.stat().st_size // 19 and path.stat().st_size % 19 == 0
    assert np.isfinite(points).all()
    _, az, el = np.degrees(cartesian_to_spherical(points[:, :3])).T
    assert np.abs(az).max() <= 35.4 and np.abs(el).max() <= 38.7
    records = load_records(path, "avia")
    assert set(records["tag"].tolist()) == {0x10} and set(records["line"].tolist()) == set(range(6))


@pytest.mark.parametrize("frame", FRAMES)
def test_aeva_gives_one_point_per_29_bytes(real_file, frame):
    path = real_file(f"helipr_aeva/{frame}.bin")
    points = load_scan(path, "aeva")
    assert len(points) == path.stat().st_size // 29
    assert np.isfinite(points).all() and points[:, 3].min() >= 0 and points[:, 3].max() <= 1
    records = load_records(path, "aeva")
    assert records["line_index"].max() == 63
    assert -75 < np.median(records["intensity"]) < -40  # the trailing field decoded as intensity


def _avia_to_aeva_distance(avia: np.ndarray, aeva: np.ndarray) -> float:
    mapped = transform_points(sensor_to_sensor("Avia", "Aeva"), avia[:, :3].astype(np.float64))
    r, az, el = cartesian_to_spherical(mapped).T
    az, el = np.degrees(az), np.degrees(el)
    keep = (r > 5) & (r < 60) & (np.abs(az) < 55) & (el > -11.2) & (el < 7.4)
    assert keep.sum() > 500
    distances, _ = cKDTree(aeva[:, :3]).query(mapped[keep])
    return float(np.median(distances))


def test_avia_and_aeva_of_the_same_moment_agree_after_the_extrinsic(real_file):
    avia = [load_scan(real_file(f"helipr_avia/{f}.bin"), "avia") for f in FRAMES]
    aeva = [load_scan(real_file(f"helipr_aeva/{f}.bin"), "aeva") for f in FRAMES]
    same = [_avia_to_aeva_distance(avia[i], aeva[i]) for i in range(2)]
    swapped = [_avia_to_aeva_distance(avia[i], aeva[1 - i]) for i in range(2)]
    assert max(same) < 0.3
    assert all(s < w for s, w in zip(same, swapped, strict=True))


def test_kitti_scan_has_123389_points(real_file):
    points = load_scan(real_file("kitti/hdl64_000000.bin"), "kitti")
    assert points.shape == (123_389, 4) and np.isfinite(points).all()
    assert 0 <= points[:, 3].min() and points[:, 3].max() < 1
    assert np.linalg.norm(points[:, :3], axis=1).max() == pytest.approx(80.1, abs=0.2)


def test_ouster_pcap_decodes_one_full_frame(real_file):
    pcap, meta_path = real_file(f"{OUSTER}.pcap"), real_file(f"{OUSTER}.json")
    points = load_ouster_pcap(pcap, meta_path)
    assert points.shape == (119_682, 4) and np.isfinite(points).all()
    ranges = np.linalg.norm(points[:, :3], axis=1)
    assert 3.0 < ranges.min() and 331 < ranges.max() < 332


def test_ouster_pixels_lie_on_their_beam_altitudes(real_file):
    meta = read_metadata(real_file(f"{OUSTER}.json"))
    payloads = [
        p for port, p in udp_payloads(real_file(f"{OUSTER}.pcap")) if port == meta.lidar_port
    ]
    images = decode_packets(payloads, meta, "pcap")
    xyz = pixels_to_points(images["range_mm"], meta)  # (B, C, 3) sensor frame
    lidar_origin_z = meta.lidar_to_sensor[2, 3] / 1000.0
    far = images["range_mm"] > 30_000
    beam = np.broadcast_to(np.arange(meta.pixels_per_column)[:, None], far.shape)[far]
    rel = xyz[far] - [0, 0, lidar_origin_z]
    elevation = np.degrees(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])))
    for b in np.unique(beam)[::8]:
        assert np.median(elevation[beam == b]) == pytest.approx(meta.altitudes_deg[b], abs=0.05)
