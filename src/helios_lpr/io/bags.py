"""ROS bags through `rosbags` (the `bags` extra; no ROS install): ROS 1 `.bag` (one file or a
folder of split bags), ROS 2 sqlite3 (`.db3`) and MCAP (a file or a bag folder with
metadata.yaml).

`open_bag(path)` is a context manager yielding a `Bag`: its topics, the messages of one topic in
time order and their decoding (`Bag.cloud`: points, firing times and the driver layout of a
PointCloud2 or Livox CustomMsg, see `io.pointcloud2`). Every failure of the underlying reader
(truncated file, unindexed ROS 1 bag, unknown message type) becomes a `BagError` naming the file.
Message stamps are the header stamps (sensor time), read from the serialized bytes.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from helios_lpr.io.errors import ScanFormatError
from helios_lpr.io.pointcloud2 import (
    LIVOX_CUSTOM,
    LIVOX_CUSTOM_TYPES,
    Driver,
    cloud_records,
    detect_driver,
    livox_custom_records,
    timed_points,
)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
CLOUD_TYPES = (POINTCLOUD2, *LIVOX_CUSTOM_TYPES)
BAG_SUFFIXES = (".bag", ".db3", ".mcap")

# Livox CustomMsg definitions (livox_ros_driver and livox_ros_driver2 share them), registered from
# their .msg text so bags without embedded definitions still decode.
LIVOX_POINT_MSG = """uint32 offset_time
float32 x
float32 y
float32 z
uint8 reflectivity
uint8 tag
uint8 line
"""
LIVOX_CUSTOM_MSG = """std_msgs/Header header
uint64 timebase
uint32 point_num
uint8 lidar_id
uint8[3] rsvd
{package}/CustomPoint[] points
"""
TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"  # absent from rosbags' Noetic


class BagError(ScanFormatError):
    """A bag that cannot be read (the message names the file and why)."""


@dataclass(frozen=True)
class Cloud:
    """One decoded point-cloud message: (N, 4) float32 points (x, y, z m, intensity in [0, 1]),
    (N,) float64 firing times in s after `stamp_ns` (None without a time field)."""

    stamp_ns: int
    frame_id: str
    driver: Driver
    points: np.ndarray
    times_s: np.ndarray | None


def bag_paths(path: str | Path) -> list[Path]:
    """The files rosbags opens for `path`: a `.bag` file, a folder of split `.bag` files (sorted),
    a ROS 2 bag folder (with metadata.yaml) or a `.db3`/`.mcap` file. Raises BagError otherwise."""
    path = Path(path)
    if path.is_file():
        if path.suffix not in BAG_SUFFIXES:
            raise BagError(f"{path}: not a bag (expected {', '.join(BAG_SUFFIXES)})")
        return [path]
    if not path.is_dir():
        raise BagError(f"{path}: no such bag file or folder")
    if (path / "metadata.yaml").is_file():
        return [path]
    split = sorted(path.glob("*.bag"))
    if split:
        return split
    singles = sorted(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    if len(singles) == 1:
        return singles
    raise BagError(f"{path}: a folder without metadata.yaml, .bag files or one .db3/.mcap file")


def is_bag(path: str | Path) -> bool:
    """`path` is something `bag_paths` opens (no error raised)."""
    try:
        bag_paths(path)
    except BagError:
        return False
    return True


def typestore_for(ros2: bool):
    """The default message types (ROS 2 Humble or ROS 1 Noetic) plus Livox CustomMsg and (ROS 1)
    tf2_msgs/TFMessage."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types = {}
    for package in ("livox_ros_driver", "livox_ros_driver2"):
        types.update(get_types_from_msg(LIVOX_POINT_MSG, f"{package}/msg/CustomPoint"))
        text = LIVOX_CUSTOM_MSG.format(package=package)
        types.update(get_types_from_msg(text, f"{package}/msg/CustomMsg"))
    if "tf2_msgs/msg/TFMessage" not in store.types:
        types.update(get_types_from_msg(TF_MESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
    store.register(types)
    return store


def _import_rosbags():
    try:
        import rosbags  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the install
        raise BagError(
            "reading ROS bags needs the `bags` extra: pip install 'helios-lpr[bags]'"
        ) from None


@contextmanager
def open_bag(path: str | Path) -> Iterator[Bag]:
    """Open a bag (see `bag_paths`) for reading; every reader failure becomes a BagError."""
    _import_rosbags()
    from rosbags.highlevel import AnyReader

    paths = bag_paths(path)
    ros2 = paths[0].suffix != ".bag"
    try:
        reader = AnyReader(paths, default_typestore=typestore_for(ros2))
        reader.open()
    except BagError:
        raise
    except Exception as error:  # rosbags raises many kinds on damaged files
        raise BagError(f"{path}: cannot open as a ROS bag ({_reason(error)})") from None
    try:
        yield Bag(Path(path), reader)
    finally:
        reader.close()


def _reason(error: Exception) -> str:
    text = " ".join(str(arg) for arg in error.args) or type(error).__name__
    return text.splitlines()[0][:200]


class Bag:
    """An open bag: topics, messages of a topic, decoding (use through `open_bag`)."""

    def __init__(self, path: Path, reader) -> None:
        self.path, self.reader = path, reader
        self.ros2 = bool(reader.is2)

    def topics(self) -> dict[str, tuple[str, int]]:
        """topic -> (message type, message count), sorted by topic."""
        return {
            name: (info.msgtype or "?", int(info.msgcount))
            for name, info in sorted(self.reader.topics.items())
        }

    def cloud_topics(self) -> list[str]:
        """Topics of PointCloud2 or Livox CustomMsg messages."""
        return [name for name, (kind, _) in self.topics().items() if kind in CLOUD_TYPES]

    def messages(self, topics: list[str] | tuple[str, ...]) -> Iterator[tuple[str, str, bytes]]:
        """(topic, message type, serialized bytes) of `topics`, in bag time order."""
        connections = [c for c in self.reader.connections if c.topic in topics]
        if not connections:
            return
        try:
            for connection, _, raw in self.reader.messages(connections=connections):
                yield connection.topic, connection.msgtype, raw
        except BagError:
            raise
        except Exception as error:
            raise BagError(f"{self.path}: cannot read messages ({_reason(error)})") from None

    def deserialize(self, raw: bytes, msgtype: str):
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as error:
            raise BagError(f"{self.path}: cannot decode a {msgtype} ({_reason(error)})") from None

    def header(self, raw: bytes | memoryview) -> tuple[int, str]:
        """(stamp ns, frame_id) of a message that starts with a std_msgs/Header."""
        buf = memoryview(raw).cast("B")
        at = 4  # CDR: the 4-byte encapsulation header; ROS 1: the u32 seq
        if len(buf) < at + 12:
            raise BagError(f"{self.path}: a message ends inside its header (truncated)")
        sec = int.from_bytes(buf[at : at + 4], "little", signed=self.ros2)
        nsec = int.from_bytes(buf[at + 4 : at + 8], "little")
        size = int.from_bytes(buf[at + 8 : at + 12], "little")
        name = bytes(buf[at + 12 : at + 12 + size]).rstrip(b"\0").decode("utf-8", "replace")
        return sec * 1_000_000_000 + nsec, name

    def cloud(self, topic: str, msgtype: str, raw: bytes, index: int) -> Cloud:
        """Decode message `index` of `topic` into points and times after its header stamp."""
        where = f"{self.path} {topic} message {index}"
        stamp_ns, frame_id = self.header(raw)
        if msgtype in LIVOX_CUSTOM_TYPES:
            time_base, records = livox_custom_records(raw, self.ros2, where)
            points, times = timed_points(records, LIVOX_CUSTOM, stamp_ns, time_base)
            return Cloud(stamp_ns, frame_id, LIVOX_CUSTOM, points, times)
        message = self.deserialize(raw, msgtype)
        records = cloud_records(message, where)
        driver = detect_driver(frozenset(records.dtype.names))
        points, times = timed_points(records, driver, stamp_ns)
        return Cloud(stamp_ns, frame_id, driver, points, times)

    def cloud_driver(self, msgtype: str, raw: bytes, where: str) -> Driver:
        """The driver layout of one message (field names only, no point decoding)."""
        if msgtype in LIVOX_CUSTOM_TYPES:
            return LIVOX_CUSTOM
        message = self.deserialize(raw, msgtype)
        return detect_driver(frozenset(field.name for field in message.fields))
