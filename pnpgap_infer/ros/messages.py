"""The messages one accepted closure becomes, shared by the ROS 1 and ROS 2 nodes.

Both ROS versions generate message classes with the same fields; the nodes pass their own
classes in. Fields are set by keyword, which both generators accept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .core import ClosureOutput

__all__ = ["MessageTypes", "closure_messages"]


@dataclass(frozen=True)
class MessageTypes:
    """The message classes of one ROS version."""

    pose_with_covariance_stamped: Any
    string: Any
    point: Any
    marker: Any
    marker_array: Any
    color_rgba: Any


def _point(types: MessageTypes, xyz: tuple[float, float, float]) -> Any:
    return types.point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def closure_messages(
    out: ClosureOutput,
    stamp: Any,
    segments: list[tuple[Any, Any]],
    map_frame: str,
    types: MessageTypes,
) -> tuple[Any, Any, Any | None]:
    """(pose message, ids message, marker array or None) of one closure.

    ``segments`` collects the query-place lines drawn so far; it grows by one when both
    positions are known, and the marker array then draws all of them.
    """
    msg = types.pose_with_covariance_stamped()
    msg.header.stamp = stamp
    msg.header.frame_id = out.closure.place_id
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = out.position
    q = out.orientation_xyzw
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q
    msg.pose.covariance = list(out.covariance)
    ids = types.string(data=out.ids_json())
    if out.query_position is None or out.place_position is None:
        return msg, ids, None
    segments.append((_point(types, out.query_position), _point(types, out.place_position)))
    marker = types.marker()
    marker.header.frame_id = map_frame
    marker.header.stamp = stamp
    marker.ns, marker.id = "pnpgap_closures", 0
    marker.type, marker.action = types.marker.LINE_LIST, types.marker.ADD
    marker.scale.x = 0.2
    marker.pose.orientation.w = 1.0
    marker.color = types.color_rgba(r=1.0, g=0.1, b=0.1, a=1.0)
    marker.points = [p for pair in segments for p in pair]
    return msg, ids, types.marker_array(markers=[marker])
