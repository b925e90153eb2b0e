"""ROS bags: every driver layout decoded from bags written with rosbags' writers (ROS 1, ROS 2
sqlite3, MCAP) gives back the raw reader's points, intensities and firing times."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags")

from _bag_helpers import STAMP_NS, raw_records, write_cloud  # noqa: E402
from helios_lpr.io.bag_export import LIVOX_CUSTOM  # noqa: E402
from helios_lpr.io.bag_writer import BagWriter  # noqa: E402
from helios_lpr.io.bags import BagError, open_bag  # noqa: E402
from helios_lpr.io.errors import ScanFormatError  # noqa: E402
from helios_lpr.io.pointcloud2 import cloud_records  # noqa: E402
from helios_lpr.io.records import TIME_FIELDS  # noqa: E402
from helios_lpr.io.scans import records_to_points  # noqa: E402

STORAGES = ("ros1", "sqlite3", "mcap")
# driver layout -> (raw HeLiPR layout it is made from, driver name decoded, sensor)
CASES = {
    "ouster": ("ouster", "ouster", "Ouster"),
    "ouster-native": ("ouster", "ouster-native", "Ouster"),
    "velodyne": ("velodyne", "velodyne", "Velodyne"),
    LIVOX_CUSTOM: ("avia", "livox", "Avia"),
    "livox2": ("avia", "livox2", "Avia"),
    "aeva": ("aeva29", "aeva", "Aeva"),
    "hesai": ("velodyne", "hesai-robosense", None),
    "robosense": ("velodyne", "hesai-robosense", None),
    "nebula": ("velodyne", "nebula", None),
}


def bag_path(tmp_path, storage: str, name: str = "Town01"):
    return tmp_path / (f"{name}.bag" if storage == "ros1" else name)


def read_clouds(path):
    with open_bag(path) as bag:
        (topic,) = bag.cloud_topics()
        return [bag.cloud(t, k, raw, i) for i, (t, k, raw) in enumerate(bag.messages([topic]))]


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("layout", sorted(CASES))
def test_every_driver_layout_decodes_to_the_raw_readers_points_and_times(
    tmp_path, layout, storage
):
    fmt, driver_name, sensor = CASES[layout]
    records = raw_records(fmt, np.random.default_rng(7))
    path = bag_path(tmp_path, storage)
    with BagWriter(path, storage) as bag:
        write_cloud(bag, "/lidar/points", records, fmt, layout, STAMP_NS)
    (cloud,) = read_clouds(path)
    field, scale = TIME_FIELDS[fmt]
    assert cloud.stamp_ns == STAMP_NS
    assert cloud.driver.name == driver_name and cloud.driver.sensor == sensor
    np.testing.assert_array_equal(cloud.points, records_to_points(records, fmt))
    absolute = cloud.driver.time_absolute and layout != LIVOX_CUSTOM
    # f64 absolute stamps keep about 0.3 us; integer-ns fields round float seconds to 0.5 ns
    tolerance_s = 1e-6 if absolute else 1e-9
    np.testing.assert_allclose(cloud.times_s, records[field] * scale, rtol=0, atol=tolerance_s)


def test_nan_rows_are_dropped_together_with_their_times(tmp_path):
    records = raw_records("velodyne", np.random.default_rng(1))
    records["x"][[3, 10, 11]] = np.nan
    records["intensity"][20] = np.inf
    path = bag_path(tmp_path, "mcap")
    with BagWriter(path, "mcap") as bag:
        write_cloud(bag, "/velodyne_points", records, "velodyne", "velodyne", STAMP_NS)
    (cloud,) = read_clouds(path)
    keep = np.ones(len(records), bool)
    keep[[3, 10, 11, 20]] = False
    assert len(cloud.points) == keep.sum() and np.isfinite(cloud.points).all()
    np.testing.assert_allclose(cloud.times_s, records["time"][keep].astype(np.float64))


def test_the_field_table_decides_offsets_endianness_and_row_padding():
    rng = np.random.default_rng(4)
    values = rng.normal(size=(2, 3, 3)).astype(">f4")  # (H, W, xyz) big-endian
    step, row_step = 16, 3 * 16 + 8  # 4 padding bytes per point, 8 per row
    data = np.zeros((2, row_step), np.uint8)
    for r in range(2):
        for c in range(3):
            data[r, c * step : c * step + 12] = np.frombuffer(values[r, c].tobytes(), np.uint8)
    fields = [
        SimpleNamespace(name=a, offset=4 * i, datatype=7, count=1) for i, a in enumerate("xyz")
    ]
    message = SimpleNamespace(
        fields=fields, point_step=step, row_step=row_step, width=3, height=2,
        is_bigendian=True, data=data.reshape(-1),
    )  # fmt: skip
    records = cloud_records(message, "test")
    np.testing.assert_array_equal(records["y"], values[:, :, 1].reshape(-1))


def test_unknown_field_datatypes_and_clouds_without_xyz_are_refused_naming_the_field():
    def message(fields):
        return SimpleNamespace(
            fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
            point_step=16, row_step=16, width=1, height=1, is_bigendian=False,
            data=np.zeros(16, np.uint8),
        )  # fmt: skip

    with pytest.raises(ScanFormatError, match="'intensity' has unknown PointField datatype 9"):
        cloud_records(message([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 9)]), "b")
    with pytest.raises(ScanFormatError, match=r"lack \['z'\]"):
        cloud_records(message([("x", 0, 7), ("y", 4, 7)]), "b")
    with pytest.raises(ScanFormatError, match="past point_step"):
        cloud_records(message([("x", 0, 7), ("y", 4, 7), ("z", 14, 7)]), "b")


def test_a_truncated_bag_is_refused_naming_the_file(tmp_path):
    records = raw_records("velodyne", np.random.default_rng(2))
    path = tmp_path / "Town01.bag"
    with BagWriter(path, "ros1") as bag:
        for k in range(3):
            write_cloud(bag, "/points", records, "velodyne", "velodyne", STAMP_NS + k * 10**8)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(BagError, match="Town01.bag"):
        read_clouds(path)


def test_split_ros1_bags_in_a_folder_read_as_one_recording(tmp_path):
    records = raw_records("ouster", np.random.default_rng(3))
    for part in range(2):
        with BagWriter(tmp_path / "Town01" / f"part_{part}.bag", "ros1") as bag:
            for k in range(2):
                stamp = STAMP_NS + (2 * part + k) * 10**8
                write_cloud(bag, "/os/points", records, "ouster", "ouster", stamp)
    clouds = read_clouds(tmp_path / "Town01")
    assert [c.stamp_ns for c in clouds] == [STAMP_NS + k * 10**8 for k in range(4)]


def test_a_real_ouster_frame_as_an_organised_native_cloud_decodes_like_the_pcap_reader(
    tmp_path, real_file
):
    from helios_lpr.io.ouster_pcap import (
        decode_packets,
        load_ouster_pcap,
        pixels_to_points,
        read_metadata,
        udp_payloads,
    )

    pcap = real_file("ouster/OS-2-128-U1_v2.3.0_1024x10.pcap")
    json_path = real_file("ouster/OS-2-128-U1_v2.3.0_1024x10.json")
    meta = read_metadata(json_path)
    packets = [p for port, p in udp_payloads(pcap) if port == meta.lidar_port]
    images = decode_packets(packets, meta, str(pcap))  # (B, C) each
    xyz = pixels_to_points(images["range_mm"], meta).astype(np.float32)  # (B, C, 3)
    xyz[images["range_mm"] == 0] = np.nan  # no return: NaN, as drivers publish it
    b, c = images["range_mm"].shape
    from helios_lpr.io.bag_export import LAYOUTS

    records = np.zeros((b, c), LAYOUTS["ouster-native"])  # organised: height B, width C
    for axis, name in enumerate("xyz"):
        records[name] = xyz[..., axis]
    records["t"] = np.arange(c)[None, :] * (100_000_000 // c)  # column firing times (ns)
    records["signal"] = np.minimum(images["signal"], 65535)
    records["range"] = images["range_mm"]
    path = tmp_path / "os.mcap"
    with BagWriter(path, "mcap") as bag:
        bag.pointcloud2("/ouster/points", STAMP_NS, "os_sensor", records)  # as ouster-ros does
    (cloud,) = read_clouds(path)
    reference = load_ouster_pcap(pcap, json_path)  # (N, 4) column-major order
    assert len(reference) == 119_682
    points, times = cloud.points, cloud.times_s  # row-major (beam, column)
    assert cloud.driver.name == "ouster-native" and len(points) == len(reference)
    order = np.lexsort(reference.T[::-1])
    np.testing.assert_allclose(points[np.lexsort(points.T[::-1])], reference[order], atol=1e-5)
    assert 0.0 <= times.min() and times.max() < 0.1
