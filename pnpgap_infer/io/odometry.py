"""Trajectories from bags: ``nav_msgs/Odometry`` (and ``geometry_msgs/PoseStamped``) topics.

The result is a timestamped :class:`~pnpgap_infer.poses.Poses` (full SE(3)), interpolated to
scan stamps by :meth:`~pnpgap_infer.poses.Poses.se3_at` like a TUM file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import DatasetError, ScanFormatError
from ..poses import Poses, trajectory_from_samples
from .rosbag import _bag_errors, _message_errors, _open_reader

__all__ = ["POSE_MSGTYPES", "pose_topics", "read_bag_trajectory"]

#: Message types a trajectory topic may carry.
POSE_MSGTYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)


def _pose_of(msg: Any) -> Any:
    """The ``geometry_msgs/Pose`` inside any of :data:`POSE_MSGTYPES`."""
    pose = msg.pose
    return pose.pose if hasattr(pose, "pose") else pose


def pose_topics(path: str | Path) -> dict[str, str]:
    """Topics of a bag that carry poses: topic -> message type.

    Raises:
        ImportError: ``rosbags`` is not installed. ScanFormatError: unreadable bag.
    """
    path = Path(path)
    reader = _open_reader(path)
    try:
        with reader:
            return {
                c.topic: c.msgtype
                for c in sorted(reader.connections, key=lambda c: c.topic)
                if c.msgtype in POSE_MSGTYPES
            }
    except _bag_errors() as err:
        raise ScanFormatError(f"{path}: cannot read bag ({type(err).__name__}: {err})") from err


def read_bag_trajectory(path: str | Path, topic: str) -> Poses:
    """Read every pose message of ``topic`` as a trajectory stamped by the message headers.

    Args:
        path: ROS1 ``.bag``, ROS2 bag folder, ``.db3`` or ``.mcap``.
        topic: a ``nav_msgs/Odometry``, ``PoseStamped`` or ``PoseWithCovarianceStamped`` topic.

    Returns:
        Poses with ``format "tum"`` (positions, rotations, timestamps in seconds).

    Raises:
        ImportError: ``rosbags`` is not installed.
        DatasetError: the topic is missing (the pose topics are listed), holds no messages, or
            a message cannot be decoded (its index is named).
        ScanFormatError: unreadable bag.
    """
    path = Path(path)
    reader = _open_reader(path)
    times: list[float] = []
    positions: list[list[float]] = []
    quats: list[list[float]] = []
    try:
        with reader:
            connections = [c for c in reader.connections if c.topic == topic]
            usable = [c for c in connections if c.msgtype in POSE_MSGTYPES]
            if not usable:
                found = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections
                                if c.msgtype in POSE_MSGTYPES})  # fmt: skip
                what = (
                    f"topic {topic!r} is {connections[0].msgtype}, not a pose type"
                    if connections
                    else f"no topic {topic!r}"
                )
                raise DatasetError(
                    f"{path}: {what}; odometry/pose topics in this bag: {found or 'none'}"
                )
            for index, (connection, bag_ns, raw) in enumerate(reader.messages(usable)):
                try:
                    msg = reader.deserialize(raw, connection.msgtype)
                    stamp = msg.header.stamp
                    stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec) or int(bag_ns)
                    pose = _pose_of(msg)
                    p, q = pose.position, pose.orientation
                    positions.append([float(p.x), float(p.y), float(p.z)])
                    quats.append([float(q.x), float(q.y), float(q.z), float(q.w)])
                    times.append(stamp_ns / 1e9)
                except _message_errors() as err:
                    raise DatasetError(
                        f"{path}:{topic}[{index}]: cannot decode the pose message "
                        f"({type(err).__name__}: {str(err)[:200]})"
                    ) from err
    except _bag_errors() as err:
        raise ScanFormatError(f"{path}: cannot read bag ({type(err).__name__}: {err})") from err
    if not times:
        raise DatasetError(
            f"{path}: odometry topic {topic!r} has no messages; expected poses covering the scans"
        )
    return trajectory_from_samples(times, positions, quats, source=f"{path}:{topic}")
