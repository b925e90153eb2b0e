"""Writing ROS bags with `rosbags`' writers (ROS 1 `.bag`, ROS 2 sqlite3 or MCAP): point clouds as
`sensor_msgs/PointCloud2` (field table from a NumPy structured array) or Livox `CustomMsg`, poses
as `/tf`, `/tf_static` or `nav_msgs/Odometry`. Used to turn simulated drives into bags (tests,
benchmarks) and to write results a ROS user can replay.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import TracebackType

import numpy as np

from helios_lpr.io.bags import typestore_for

STORAGES = ("ros1", "sqlite3", "mcap")
# NumPy kinds + sizes -> sensor_msgs/PointField datatypes
_DATATYPES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


class BagWriter:
    """`with BagWriter(path, "mcap") as bag: bag.pointcloud2(...)`; the path must not exist.

    ROS 2: a path ending in `.mcap` / `.db3` becomes that single storage file (rosbags reads it
    without metadata.yaml); any other path a bag folder.
    """

    def __init__(self, path: str | Path, storage: str) -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        self.path, self.storage = Path(path), storage
        self.ros2 = storage != "ros1"
        self.store = typestore_for(self.ros2)
        self.connections: dict[str, object] = {}
        self.writer = None

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.ros2:
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(self._folder(), version=9, storage_plugin=plugin)
        else:
            self.writer = Writer1(self.path)
        self.writer.open()
        return self

    def _single_file(self) -> bool:
        """A ROS 2 path named like its storage file (`x.mcap`, `x.db3`): one file, no folder."""
        return self.ros2 and self.path.suffix in (".mcap", ".db3")

    def _folder(self) -> Path:
        if not self._single_file():
            return self.path
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already, not overwriting")
        return self.path.with_name(f".{self.path.name}.{os.getpid()}.bag")

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self.writer.close()
        if self._single_file():  # the bag folder's one storage file becomes `path`
            folder = self._folder()
            if kind is None:
                (storage,) = [p for p in folder.iterdir() if p.suffix == self.path.suffix]
                os.replace(storage, self.path)
            shutil.rmtree(folder, ignore_errors=True)

    def write_message(
        self, topic: str, msgtype: str, stamp_ns: int, message, log_ns: int | None = None
    ) -> None:
        """Serialize and write; the bag (receive) time is `log_ns`, by default the stamp."""
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.store
            )
        if self.ros2:
            data = self.store.serialize_cdr(message, msgtype)
        else:
            data = self.store.serialize_ros1(message, msgtype)
        when = int(stamp_ns if log_ns is None else log_ns)
        self.writer.write(self.connections[topic], when, data)

    def register(self, msg_text: str, msgtype: str) -> None:
        """Add a message type from its .msg text (e.g. pose_graph_tools_msgs/msg/PoseGraphEdge)."""
        from rosbags.typesys import get_types_from_msg

        self.store.register(get_types_from_msg(msg_text, msgtype))

    def header(self, stamp_ns: int, frame_id: str):
        types = self.store.types
        stamp = types["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns) // 1_000_000_000, nanosec=int(stamp_ns) % 1_000_000_000
        )
        extra = {} if self.ros2 else {"seq": 0}
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **extra)

    def pointcloud2(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        records: np.ndarray,
        log_ns: int | None = None,
    ) -> None:
        """One cloud whose field table is the structured dtype of `records` (names, offsets,
        types; little-endian; itemsize = point_step): (N,) records give an unorganised cloud
        (height 1), (H, W) an organised one; bag time `log_ns` (default: the header stamp)."""
        types = self.store.types
        field_type = types["sensor_msgs/msg/PointField"]
        fields = []
        for name in records.dtype.names:
            kind, offset = records.dtype.fields[name][:2]
            code = _DATATYPES[f"{kind.kind}{kind.itemsize}"]
            fields.append(field_type(name=name, offset=offset, datatype=code, count=1))
        step = records.dtype.itemsize
        height, width = records.shape if records.ndim == 2 else (1, len(records))
        message = types["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, frame_id),
            height=height,
            width=width,
            fields=fields,
            is_bigendian=False,
            point_step=step,
            row_step=step * width,
            data=np.ascontiguousarray(records).view(np.uint8).reshape(-1),
            is_dense=False,
        )
        self.write_message(topic, "sensor_msgs/msg/PointCloud2", stamp_ns, message, log_ns)

    def livox_custom(
        self, topic: str, stamp_ns: int, frame_id: str, timebase_ns: int, records: np.ndarray
    ) -> None:
        """A `livox_ros_driver/CustomMsg` (records with offset_time, x, y, z, reflectivity, tag,
        line; offset_time in ns after `timebase_ns`)."""
        types = self.store.types
        point = types["livox_ros_driver/msg/CustomPoint"]
        points = [
            point(
                offset_time=int(r["offset_time"]), x=float(r["x"]), y=float(r["y"]),
                z=float(r["z"]), reflectivity=int(r["reflectivity"]), tag=int(r["tag"]),
                line=int(r["line"]),
            )
            for r in records
        ]  # fmt: skip
        message = types["livox_ros_driver/msg/CustomMsg"](
            header=self.header(stamp_ns, frame_id),
            timebase=int(timebase_ns),
            point_num=len(points),
            lidar_id=0,
            rsvd=np.zeros(3, np.uint8),
            points=points,
        )
        self.write_message(topic, "livox_ros_driver/msg/CustomMsg", stamp_ns, message)

    def _transform(self, stamp_ns: int, parent: str, child: str, pose: np.ndarray):
        from helios_lpr.geometry import pose_to_xyzquat

        types = self.store.types
        row = pose_to_xyzquat(np.asarray(pose, np.float64)[None])[0]  # x y z qx qy qz qw
        transform = types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=row[0], y=row[1], z=row[2]),
            rotation=types["geometry_msgs/msg/Quaternion"](x=row[3], y=row[4], z=row[5], w=row[6]),
        )
        return types["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, parent), child_frame_id=child, transform=transform
        )

    def tf(
        self, stamp_ns: int, parent: str, child: str, pose: np.ndarray, static: bool = False
    ) -> None:
        """One transform parent <- child (the child's pose in the parent frame, 4x4)."""
        message = self.store.types["tf2_msgs/msg/TFMessage"](
            transforms=[self._transform(stamp_ns, parent, child, pose)]
        )
        topic = "/tf_static" if static else "/tf"
        self.write_message(topic, "tf2_msgs/msg/TFMessage", stamp_ns, message)

    def geometry_pose(self, pose: np.ndarray):
        from helios_lpr.geometry import pose_to_xyzquat

        types = self.store.types
        row = pose_to_xyzquat(np.asarray(pose, np.float64)[None])[0]
        return types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=row[0], y=row[1], z=row[2]),
            orientation=types["geometry_msgs/msg/Quaternion"](
                x=row[3], y=row[4], z=row[5], w=row[6]
            ),
        )

    def pose_stamped(self, topic: str, stamp_ns: int, parent: str, pose: np.ndarray) -> None:
        """A geometry_msgs/PoseStamped (a pose in `parent`; the posed frame is not named)."""
        message = self.store.types["geometry_msgs/msg/PoseStamped"](
            header=self.header(stamp_ns, parent), pose=self.geometry_pose(pose)
        )
        self.write_message(topic, "geometry_msgs/msg/PoseStamped", stamp_ns, message)

    def odometry(
        self, topic: str, stamp_ns: int, parent: str, child: str, pose: np.ndarray
    ) -> None:
        """A nav_msgs/Odometry with the pose of `child` in `parent` (covariances and twist 0)."""
        types = self.store.types
        geometry_pose = self.geometry_pose(pose)
        zero3 = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        message = types["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, parent),
            child_frame_id=child,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](
                pose=geometry_pose, covariance=np.zeros(36)
            ),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3),
                covariance=np.zeros(36),
            ),
        )
        self.write_message(topic, "nav_msgs/msg/Odometry", stamp_ns, message)
