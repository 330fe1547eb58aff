"""One retrieved place (:class:`Match`), as :meth:`PlaceDatabase.search` and the recognizer
return it; with a stored full pose it composes the loop-closure edge (:mod:`pnpgap_infer.se3`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from .se3 import LoopClosureEdge, compose_loop_closure

__all__ = ["Match"]


@dataclass(frozen=True)
class Match:
    """One retrieved place.

    Attributes:
        rank: 0 for the best match.
        row: the place's row in the database (order of addition).
        scan_id: the place id given at ``add`` (or the row number as text).
        similarity: inner product of the unit descriptors, in [-1, 1]; higher is more alike.
        distance: L2 distance of the unit descriptors, ``sqrt(2 - 2 * similarity)``.
        pose: the place's (x, y, z) in metres, if one was given.
        timestamp: the place's time in seconds, if one was given.
        segment: the place's segment label, if one was given.
        score: the final score in [0, 1], higher meaning more likely the same place; a fixed
            calibrated map of the descriptor similarity and, after stage 2, the Scan Context
            distance (:mod:`pnpgap_infer.verify.score`), so it means the same in every database.
        verified: stage 2 ran on this match and its score reached the verification threshold.
        yaw_deg: yaw of the query sensor relative to the place sensor (stage 2), else None.
        relative_pose: 4x4 float64 query sensor frame -> place sensor frame
            (``p_place = T @ p_query``), from registration when places keep points, else None.
        scan_context_distance: stage 2's Scan Context distance in [0, 1], else None.
        place_pose: 4x4 float64 map pose of the place sensor (``p_map = P @ p_place``) when
            the place was added with an orientation (a pose matrix or a quaternion), else
            None (``pose`` still gives its position).
    """

    rank: int
    row: int
    scan_id: str
    similarity: float
    distance: float
    pose: tuple[float, float, float] | None
    timestamp: float | None
    segment: int | None
    score: float = 0.0
    verified: bool = False
    yaw_deg: float | None = None
    relative_pose: npt.NDArray[np.float64] | None = field(default=None, compare=False)
    scan_context_distance: float | None = None
    place_pose: npt.NDArray[np.float64] | None = field(default=None, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``pnpgap query --json``), with ``implied_query_pose`` (the query
        sensor's map pose by this match, :meth:`loop_closure`) or ``None``."""
        values = {name: getattr(self, name) for name in self.__dataclass_fields__}
        values["pose"] = list(self.pose) if self.pose is not None else None
        for name in ("relative_pose", "place_pose"):
            matrix = getattr(self, name)
            values[name] = None if matrix is None else np.asarray(matrix).tolist()
        edge = self.loop_closure()
        values["implied_query_pose"] = None if edge is None else edge.implied_query_pose.tolist()
        return values

    def loop_closure(self, query_pose: npt.ArrayLike | None = None) -> LoopClosureEdge | None:
        """The loop-closure edge of this match and the query pose it implies.

        Needs ``place_pose`` and ``relative_pose`` (registration); frames as in
        :func:`pnpgap_infer.se3.compose_loop_closure`.

        Args:
            query_pose: (4, 4) odometry pose of the query sensor, to measure the drift.

        Returns:
            The composed edge, or ``None`` when the place has no stored orientation or the
            match no relative pose.

        Raises:
            PoseError: ``query_pose`` is not a 4x4 / 3x4 rigid transform.
        """
        if self.place_pose is None or self.relative_pose is None:
            return None
        return compose_loop_closure(self.place_pose, self.relative_pose, query_pose)
