"""ROS bags -> `BagSource`s for `prepare_sources`: one LiDAR topic of one bag, its header stamps,
driver layout, sensor and poses.

- Topics: every PointCloud2 / Livox CustomMsg topic becomes its own sequence (a heterogeneous rig
  in one bag) unless `topics` picks some; a bag without one is refused, listing its topics.
- Sensor: `sensor` when given (one topic only), else the driver layout's (`io.pointcloud2.DRIVERS`),
  else a keyword of the frame id (`FRAME_SENSORS`), else `Lidar` with the generic preprocessing
  (no Livox crop; undistorted only when the layout has firing times) and a note in the report.
  Two topics of one bag claiming one sensor are refused.
- Poses (sensor -> world): a `nav_msgs/Odometry` or `geometry_msgs/PoseStamped` topic
  (`poses_topic`; its child frame carried to the LiDAR frame through /tf_static when linked), else
  `/tf` + `/tf_static` chained from the LiDAR frame to its root, or with `odometry="kiss-icp"`
  LiDAR odometry on the topic's own clouds with their firing times.
- Sequence name: `sequence`, else the bag's file or folder name; it must read `<Place><NN>`.
- Checked before any work: header stamps increase strictly; messages are decoded only for the
  keyframes (streamed, one message in memory at a time).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from helios_lpr.io.bag_poses import TfTree
from helios_lpr.io.bags import Bag, BagError, bag_paths, open_bag
from helios_lpr.io.pointcloud2 import Driver
from helios_lpr.preparation.sources import trajectory_hash
from helios_lpr.preparation.undistort import Trajectory

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.preparation.pipeline import PrepareOptions, SequenceReport

UNKNOWN_SENSOR = "Lidar"
# lower-case frame-id keywords -> sensor token (first match wins)
FRAME_SENSORS = (
    ("ouster", "Ouster"),
    ("os_sensor", "Ouster"),
    ("velodyne", "Velodyne"),
    ("vlp", "Velodyne"),
    ("livox", "Avia"),
    ("avia", "Avia"),
    ("aeva", "Aeva"),
    ("hesai", "Hesai"),
    ("pandar", "Hesai"),
    ("rslidar", "Robosense"),
    ("robosense", "Robosense"),
)
CATALOG_SENSORS = ("Aeva", "Avia", "Ouster", "Velodyne")  # with their own preprocessing


@dataclass
class BagSource:
    """One LiDAR topic of one bag (satisfies `pipeline.ScanSource`)."""

    folder_name: str
    sequence: str
    sensor: str
    bag: Path
    topic: str
    timestamps_ns: np.ndarray  # (N,) int64 header stamps, increasing
    trajectory: Trajectory
    timed: bool
    livox: bool
    note: str = ""
    bag_files: list[tuple[str, int]] = field(default_factory=list)  # (name, bytes)

    @property
    def origin(self) -> str:
        return f"{self.bag} {self.topic}"

    def read_timed(
        self, indices: Sequence[int]
    ) -> Iterator[tuple[np.ndarray, np.ndarray | None, str]]:
        """Stream the topic once; decode the messages at `indices` (increasing)."""
        wanted = list(indices)
        if not wanted:
            return
        with open_bag(self.bag) as bag:
            position = 0
            for index, (topic, kind, raw) in enumerate(bag.messages([self.topic])):
                if index != wanted[position]:
                    continue
                cloud = bag.cloud(topic, kind, raw, index)
                yield cloud.points, cloud.times_s, f"{self.bag} {topic} message {index}"
                position += 1
                if position == len(wanted):
                    return

    def fingerprint(self) -> dict:
        stamps = np.ascontiguousarray(self.timestamps_ns, np.int64).tobytes()
        return {
            "bag_files": [list(item) for item in self.bag_files],
            "topic": self.topic,
            "messages": len(self.timestamps_ns),
            "stamps_sha256": hashlib.sha256(stamps).hexdigest(),
            "poses_sha256": trajectory_hash(self.trajectory),
        }


@dataclass
class _Topic:
    """What one pass over a topic's headers tells: stamps, frame id, driver of the first message."""

    name: str
    stamps_ns: np.ndarray
    frame_id: str
    driver: Driver


def discover_bags(
    bags: Sequence[str | Path],
    topics: Sequence[str] = (),
    sensor: str | None = None,
    poses_topic: str | None = None,
    sequence: str | None = None,
    odometry: str | None = None,
) -> list[BagSource]:
    """Every chosen LiDAR topic of every bag (module docstring); raises BagError/ValueError naming
    the bag and the problem. odometry="kiss-icp": poses from LiDAR odometry on each topic's own
    clouds (`preparation.odometry`), not from the bag."""
    if odometry not in (None, "kiss-icp"):
        raise ValueError(f"unknown odometry {odometry!r}; known: kiss-icp")
    if odometry is not None and poses_topic is not None:
        raise ValueError("give either a poses topic or an odometry, not both")
    if sequence is not None and len(bags) > 1:
        raise ValueError("a sequence name applies to one bag; name the bags like Town01.mcap")
    sources: list[BagSource] = []
    for path in bags:
        found = _bag_sources(Path(path), tuple(topics), sensor, poses_topic, sequence, odometry)
        sources.extend(found)
    names = [s.folder_name for s in sources]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"two bags give the same folder {twice[0]}; rename one or pass one bag")
    return sorted(sources, key=lambda s: s.folder_name)


def _bag_sources(
    path: Path,
    topics: tuple[str, ...],
    sensor: str | None,
    poses_topic: str | None,
    sequence: str | None,
    odometry: str | None,
) -> list[BagSource]:
    sequence = sequence or _sequence_name(path)
    with open_bag(path) as bag:
        chosen = _choose_topics(bag, topics)
        if sensor is not None and len(chosen) > 1:
            raise ValueError(
                f"{path}: --sensor names one sensor but {len(chosen)} LiDAR topics are chosen "
                f"({', '.join(chosen)}); pick one with --topic"
            )
        infos = [_read_topic(bag, name) for name in chosen]
        sensors = [_sensor_of(info, sensor) for info in infos]  # (name, note) per topic
        _refuse_shared_sensors(path, [i.name for i in infos], [name for name, _ in sensors])
        tf = None
        out = []
        for info, (name, note) in zip(infos, sensors, strict=True):
            if odometry is not None:
                trajectory = _odometry_trajectory(bag, info)
            else:
                trajectory, tf = _trajectory(bag, info, poses_topic, tf)
            out.append(_source(path, sequence, name, note, info, trajectory))
    return out


def _sequence_name(path: Path) -> str:
    """`Town01.mcap`, `Town01.bag`, a bag folder `Town01/` -> `Town01`."""
    return path.name.split(".")[0]


def _choose_topics(bag: Bag, topics: tuple[str, ...]) -> list[str]:
    clouds = bag.cloud_topics()
    listing = ", ".join(f"{t} ({kind})" for t, (kind, _) in bag.topics().items()) or "none"
    if not clouds:
        raise BagError(f"{bag.path}: no PointCloud2 or Livox CustomMsg topic (topics: {listing})")
    for topic in topics:
        if topic not in clouds:
            raise BagError(f"{bag.path}: {topic} is not a point-cloud topic (topics: {listing})")
    return list(topics) or clouds


def _read_topic(bag: Bag, topic: str) -> _Topic:
    """Header stamps of every message (bytes only) and the driver of the first message."""
    stamps, frame_id, driver = [], "", None
    for index, (_, kind, raw) in enumerate(bag.messages([topic])):
        stamp, frame = bag.header(raw)
        if index == 0:
            frame_id = frame
            driver = bag.cloud_driver(kind, raw, f"{bag.path} {topic} message 0")
        if stamps and stamp <= stamps[-1]:
            raise BagError(
                f"{bag.path}: {topic} message {index} has header stamp {stamp} ns, not after "
                f"the previous one ({stamps[-1]} ns): stamps going backwards"
            )
        stamps.append(stamp)
    if not stamps:
        raise BagError(f"{bag.path}: {topic} has no messages")
    return _Topic(topic, np.array(stamps, np.int64), frame_id, driver)


def _sensor_of(info: _Topic, sensor: str | None) -> tuple[str, str]:
    """(sensor token, note) for a topic."""
    if sensor is not None:
        name = sensor
    elif info.driver.sensor is not None:
        name = info.driver.sensor
    else:
        frame = info.frame_id.lower()
        name = next((token for key, token in FRAME_SENSORS if key in frame), UNKNOWN_SENSOR)
    note = ""
    if name not in CATALOG_SENSORS:
        note = (
            f"sensor {name} ({info.driver.name} layout, frame {info.frame_id!r}) is not one of "
            f"{', '.join(CATALOG_SENSORS)}: generic preprocessing"
        )
    if info.driver.time_field is None:
        note = (note + "; " if note else "") + "no per-point times: not undistorted"
    return name, note


def _trajectory(
    bag: Bag, info: _Topic, poses_topic: str | None, tf: TfTree | None
) -> tuple[Trajectory, TfTree | None]:
    """Sensor -> world poses of the topic's frame; the TF tree is read once per bag."""
    from helios_lpr.io.bag_poses import topic_poses

    has_tf = any(t in bag.topics() for t in ("/tf", "/tf_static"))
    if tf is None and has_tf:
        tf = TfTree.read(bag)
    if poses_topic is not None:
        poses = topic_poses(bag, poses_topic)
        mount = None
        if tf is not None and poses.child:
            mount = tf.static_between(poses.child, info.frame_id)
        values = poses.poses if mount is None else poses.poses @ mount
        return Trajectory(poses.stamps_ns, values, f"{bag.path} {poses_topic}"), tf
    if tf is None:
        raise BagError(
            f"{bag.path}: no poses for {info.name}: the bag has no /tf; pass --poses-topic "
            "(nav_msgs/Odometry or geometry_msgs/PoseStamped)"
        )
    poses = tf.trajectory(info.frame_id)
    return Trajectory(poses.stamps_ns, poses.poses, f"{bag.path} /tf {poses.parent}"), tf


def _odometry_trajectory(bag: Bag, info: _Topic) -> Trajectory:
    """kiss-icp on every message of the topic (streamed), sensor poses at the header stamps."""
    from helios_lpr.preparation.odometry import kiss_icp_poses

    def clouds():
        for index, (topic, kind, raw) in enumerate(bag.messages([info.name])):
            cloud = bag.cloud(topic, kind, raw, index)
            yield cloud.stamp_ns, cloud.points, cloud.times_s

    stamps, poses = kiss_icp_poses(clouds())
    return Trajectory(stamps, poses, f"{bag.path} {info.name} kiss-icp odometry")


def _source(
    path: Path, sequence: str, sensor: str, note: str, info: _Topic, trajectory: Trajectory
) -> BagSource:
    from helios_lpr.types import FolderName

    folder = f"{sequence}-{sensor}"
    try:
        FolderName.parse(folder)
    except ValueError:
        raise ValueError(
            f"{path}: {folder!r} is not a <Place><NN>-<Sensor> folder name; name the bag like "
            "Town01.mcap or pass --sequence Town01 (and --sensor letters and digits only)"
        ) from None
    files = [(p.name, p.stat().st_size) for p in _files(path)]
    return BagSource(
        folder, sequence, sensor, path, info.name, info.stamps_ns, trajectory,
        info.driver.time_field is not None, sensor == "Avia", note, files,
    )  # fmt: skip


def _files(path: Path) -> list[Path]:
    found = []
    for item in bag_paths(path):
        found.extend(sorted(p for p in item.iterdir() if p.is_file()) if item.is_dir() else [item])
    return found


def _refuse_shared_sensors(path: Path, topics: list[str], sensors: list[str]) -> None:
    by_sensor: dict[str, list[str]] = {}
    for topic, sensor in zip(topics, sensors, strict=True):
        by_sensor.setdefault(sensor, []).append(topic)
    for sensor, claimed in by_sensor.items():
        if len(claimed) > 1:
            raise ValueError(
                f"{path}: topics {', '.join(claimed)} both claim sensor {sensor}; prepare them one "
                "at a time with --topic T --sensor NAME"
            )


def prepare_bags(
    bags: Sequence[str | Path],
    out: str | Path,
    options: PrepareOptions | None = None,
    topics: Sequence[str] = (),
    sensor: str | None = None,
    poses_topic: str | None = None,
    sequence: str | None = None,
    workers: int = 1,
    progress: bool = True,
    odometry: str | None = None,
) -> list[SequenceReport]:
    """`helios prepare BAG...`: `discover_bags`, then the raw-tree pipeline (`prepare_sources`)."""
    from helios_lpr.preparation.pipeline import prepare_sources

    sources = discover_bags(bags, topics, sensor, poses_topic, sequence, odometry)
    return prepare_sources(sources, out, options, workers, progress)


def benchmark_folders(
    inputs: Sequence[str | Path],
    root: str | Path,
    topics: Sequence[str] = (),
    poses_topic: str | None = None,
    odometry: str | None = None,
    progress: bool = False,
) -> list[Path]:
    """Benchmark folders for `inputs` in order: a bag is prepared into `root` (resumable: a rerun
    reuses its folders) and gives its folders, sorted; anything else is taken as a folder."""
    from helios_lpr.io.bags import is_bag

    folders: list[Path] = []
    for path in inputs:
        if is_bag(path):
            reports = prepare_bags([path], root, topics=topics, poses_topic=poses_topic,
                                   progress=progress, odometry=odometry)  # fmt: skip
            folders.extend(Path(root) / report.folder for report in reports)
        else:
            folders.append(Path(path))
    return folders
