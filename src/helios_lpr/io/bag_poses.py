"""Poses from a bag: a `nav_msgs/Odometry` or `geometry_msgs/PoseStamped` topic, or TF.

`TfTree` holds every `/tf` (time-stamped) and `/tf_static` edge parent <- child; `trajectory(frame)`
chains the edges from the root down to `frame`, each dynamic edge interpolated (slerp + linear,
`preparation.Trajectory`) at the union of their stamps within the span they all cover, and
`static_between(ancestor, frame)` composes static edges only. `topic_poses` reads a pose topic.
All return 4x4 poses of the child in the parent frame (float64) and int64 ns stamps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from helios_lpr.io.bags import Bag, BagError

TF_TOPICS = ("/tf", "/tf_static")
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")


def _pose(position, orientation) -> np.ndarray:
    from helios_lpr.geometry import pose_from_xyzquat

    row = [position.x, position.y, position.z, orientation.x, orientation.y, orientation.z,
           orientation.w]  # fmt: skip
    return pose_from_xyzquat(np.array(row, np.float64))


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass
class FramePoses:
    """Poses of `child` in `parent` at `stamps_ns` ((K,) int64 increasing; (K, 4, 4))."""

    parent: str
    child: str
    stamps_ns: np.ndarray
    poses: np.ndarray


def _sorted_unique(stamps: list[int], poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stamps sorted, a repeated stamp keeps its last pose."""
    by_stamp = dict(zip(stamps, poses, strict=True))
    keys = np.array(sorted(by_stamp), np.int64)
    return keys, np.stack([by_stamp[int(k)] for k in keys])


def topic_poses(bag: Bag, topic: str) -> FramePoses:
    """An Odometry (pose of child_frame_id in header.frame_id) or PoseStamped topic (child '')."""
    topics = bag.topics()
    if topic not in topics:
        raise BagError(f"{bag.path}: no topic {topic} (topics: {', '.join(topics)})")
    msgtype = topics[topic][0]
    if msgtype not in POSE_TYPES:
        raise BagError(f"{bag.path}: {topic} is a {msgtype}, not one of {', '.join(POSE_TYPES)}")
    stamps, poses, parent, child = [], [], "", ""
    for _, kind, raw in bag.messages([topic]):
        message = bag.deserialize(raw, kind)
        pose = message.pose.pose if kind == POSE_TYPES[0] else message.pose
        stamps.append(_stamp_ns(message.header))
        poses.append(_pose(pose.position, pose.orientation))
        parent = message.header.frame_id
        child = getattr(message, "child_frame_id", "")
    if not stamps:
        raise BagError(f"{bag.path}: pose topic {topic} has no messages")
    keys, values = _sorted_unique(stamps, poses)
    return FramePoses(parent, child, keys, values)


@dataclass
class TfTree:
    """TF edges by child frame: (parent, stamps (K,) or None for static, poses (K, 4, 4))."""

    edges: dict[str, tuple[str, np.ndarray | None, np.ndarray]] = field(default_factory=dict)
    source: str = "tf"

    @classmethod
    def read(cls, bag: Bag) -> TfTree:
        dynamic: dict[tuple[str, str], tuple[list[int], list[np.ndarray]]] = {}
        static: dict[str, tuple[str, np.ndarray]] = {}
        for topic, kind, raw in bag.messages([t for t in TF_TOPICS if t in bag.topics()]):
            for item in bag.deserialize(raw, kind).transforms:
                parent, child = item.header.frame_id.lstrip("/"), item.child_frame_id.lstrip("/")
                pose = _pose(item.transform.translation, item.transform.rotation)
                if topic == "/tf_static":
                    static[child] = (parent, pose)
                else:
                    stamps, poses = dynamic.setdefault((parent, child), ([], []))
                    stamps.append(_stamp_ns(item.header))
                    poses.append(pose)
        edges: dict[str, tuple[str, np.ndarray | None, np.ndarray]] = {
            child: (parent, None, pose[None]) for child, (parent, pose) in static.items()
        }
        for (parent, child), (stamps, poses) in dynamic.items():
            edges[child] = (parent, *_sorted_unique(stamps, poses))
        return cls(edges, f"{bag.path} /tf")

    def chain(self, frame: str) -> list[str]:
        """`frame` and its ancestors up to the root (child first)."""
        frames = [frame.lstrip("/")]
        while frames[-1] in self.edges:
            parent = self.edges[frames[-1]][0]
            if parent in frames:
                raise BagError(f"{self.source}: TF frames form a loop at {parent}")
            frames.append(parent)
        return frames

    def static_between(self, ancestor: str, frame: str) -> np.ndarray | None:
        """Pose of `frame` in `ancestor` through static edges only (None when not so linked)."""
        frames = self.chain(frame)
        if ancestor.lstrip("/") not in frames:
            return None
        pose = np.eye(4)
        for child in frames[: frames.index(ancestor.lstrip("/"))]:
            _, stamps, poses = self.edges[child]
            if stamps is not None:
                return None
            pose = poses[0] @ pose
        return pose

    def trajectory(self, frame: str) -> FramePoses:
        """Poses of `frame` in the root of its TF tree at the stamps of the dynamic edges."""
        from helios_lpr.preparation.undistort import Trajectory

        frames = self.chain(frame)
        if len(frames) == 1:
            raise BagError(f"{self.source}: no transform to frame {frame!r} (frames: "
                           f"{', '.join(sorted(self.edges)) or 'none'})")  # fmt: skip
        links = [self.edges[child] for child in frames[:-1]]  # child first
        moving = [(stamps, poses) for _, stamps, poses in links if stamps is not None]
        if not moving:
            raise BagError(f"{self.source}: frame {frame!r} has only static transforms")
        start = max(int(s[0]) for s, _ in moving)
        stop = min(int(s[-1]) for s, _ in moving)
        knots = np.unique(np.concatenate([s for s, _ in moving]))
        knots = knots[(knots >= start) & (knots <= stop)]
        if len(knots) == 0:
            raise BagError(f"{self.source}: the transforms to {frame!r} share no time span")
        out = np.tile(np.eye(4), (len(knots), 1, 1))  # (K, 4, 4)
        for _, stamps, poses in links:
            if stamps is None:
                out = poses[0] @ out
            else:
                out = Trajectory(stamps, poses, self.source).interpolate(knots) @ out
        return FramePoses(frames[-1], frames[0], knots, out)
