"""Rigid poses (SE(3)) as stored by the place database: position + unit quaternion x y z w.

A pose is a 4x4 matrix ``T`` that maps sensor coordinates to map coordinates,
``p_map = T @ p_sensor``. The database, its files and vector-store backends keep a pose as a
position ``(3,)`` and a unit quaternion ``(4,)`` in ``qx qy qz qw`` order (ROS and TUM order);
a place added with a position only keeps a quaternion of NaN ("no orientation").

The conversions here are pure functions of numpy arrays so every backend stores the same
numbers. Quaternions are canonical (``qw >= 0``), so one rotation has one stored form.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .errors import PoseError
from .poses import quaternions_of, rotations_of

__all__ = [
    "NO_ORIENTATION",
    "has_orientation",
    "matrix_to_position_quaternion",
    "pose_parts",
    "position_quaternion_to_matrix",
]

#: The quaternion stored for a place whose orientation is unknown.
NO_ORIENTATION = np.full(4, np.nan)

# Poses come from odometry and text files with 6-9 significant digits; 1e-3 separates those
# from matrices that are not rotations (a scale, a shear, a transposed layout).
_ROTATION_TOLERANCE = 1e-3


def matrix_to_position_quaternion(
    matrix: npt.ArrayLike, *, what: str = "pose"
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Split 4x4 or 3x4 pose matrices into positions and unit quaternions ``qx qy qz qw``.

    Args:
        matrix: ``(4, 4)`` / ``(3, 4)`` or a stack ``(M, 4, 4)`` / ``(M, 3, 4)``.
        what: the argument or file named in an error message.

    Returns:
        ``(position, quaternion)``: ``(3,)`` and ``(4,)`` for one matrix, ``(M, 3)`` and
        ``(M, 4)`` for a stack; float64, ``qw >= 0``.

    Raises:
        PoseError: another shape, a non-finite value, a 3x3 part that is not a rotation or a
            4x4 whose last row is not ``0 0 0 1``.
    """
    array = np.asarray(matrix, dtype=np.float64)
    single = array.ndim == 2
    stack = array[np.newaxis] if single else array
    if stack.ndim != 3 or stack.shape[1:] not in ((4, 4), (3, 4)):
        raise PoseError(
            f"{what}: expected a 4x4 or 3x4 pose matrix (or a stack of them), "
            f"found shape {array.shape}"
        )
    _check_matrices(stack, what)
    positions = np.ascontiguousarray(stack[:, :3, 3])
    quaternions = quaternions_of(stack[:, :3, :3]) if len(stack) else np.empty((0, 4))
    if single:
        return positions[0], quaternions[0]
    return positions, quaternions


def position_quaternion_to_matrix(
    position: npt.ArrayLike, quaternion: npt.ArrayLike, *, what: str = "pose"
) -> npt.NDArray[np.float64]:
    """Build 4x4 pose matrices from positions and quaternions ``qx qy qz qw``.

    Args:
        position: ``(3,)`` or ``(M, 3)``.
        quaternion: ``(4,)`` or ``(M, 4)``, any non-zero norm (normalised here).
        what: the argument or file named in an error message.

    Returns:
        ``(4, 4)`` for one pose, ``(M, 4, 4)`` for a stack; float64.

    Raises:
        PoseError: shapes that do not pair up, a non-finite value or a zero quaternion.
    """
    xyz = np.asarray(position, dtype=np.float64)
    quat = np.asarray(quaternion, dtype=np.float64)
    single = xyz.ndim == 1 and quat.ndim == 1
    xyz2 = xyz.reshape(1, -1) if xyz.ndim == 1 else xyz
    quat2 = quat.reshape(1, -1) if quat.ndim == 1 else quat
    if (
        xyz2.ndim != 2
        or quat2.ndim != 2
        or xyz2.shape[1] != 3
        or quat2.shape[1] != 4
        or len(xyz2) != len(quat2)
    ):
        raise PoseError(
            f"{what}: expected positions (M, 3) and quaternions qx qy qz qw (M, 4), "
            f"found shapes {xyz.shape} and {quat.shape}"
        )
    if not (np.isfinite(xyz2).all() and np.isfinite(quat2).all()):
        raise PoseError(f"{what}: positions and quaternions must be finite")
    norms = np.linalg.norm(quat2, axis=1)
    if (norms < 1e-9).any():
        raise PoseError(
            f"{what}: quaternion {int(np.flatnonzero(norms < 1e-9)[0])} has zero norm "
            "(expected qx qy qz qw)"
        )
    matrices = np.tile(np.eye(4), (len(xyz2), 1, 1))
    if len(xyz2):
        matrices[:, :3, :3] = rotations_of(quat2)
        matrices[:, :3, 3] = xyz2
    return matrices[0] if single else matrices


def has_orientation(quaternions: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Which stored quaternions ``(M, 4)`` are known (not the NaN of "no orientation")."""
    quats = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    return np.asarray(np.isfinite(quats).all(axis=1))


def pose_parts(
    pose: npt.ArrayLike, *, what: str = "pose"
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Position and quaternion of one pose as a caller gives it.

    Accepted: a position ``(x, y, z)`` (the quaternion is NaN: no orientation), a 4x4 or 3x4
    pose matrix, or 7 numbers ``x y z qx qy qz qw``.

    Returns:
        ``(position (3,), quaternion (4,))`` float64.

    Raises:
        PoseError: another shape, or a bad matrix or quaternion (see the two conversions).
    """
    array = np.asarray(pose, dtype=np.float64)
    if array.shape in ((4, 4), (3, 4)):
        return matrix_to_position_quaternion(array, what=what)
    if array.shape == (3,):
        if not np.isfinite(array).all():
            raise PoseError(f"{what}: position must be finite, found {array.tolist()}")
        return array.copy(), NO_ORIENTATION.copy()
    if array.shape == (7,):
        matrix = position_quaternion_to_matrix(array[:3], array[3:], what=what)
        return matrix_to_position_quaternion(matrix, what=what)
    raise PoseError(
        f"{what}: expected (x, y, z), x y z qx qy qz qw or a 4x4 / 3x4 pose matrix, "
        f"found shape {array.shape}"
    )


def _check_matrices(stack: npt.NDArray[np.float64], what: str) -> None:
    if not np.isfinite(stack).all():
        bad = int(np.flatnonzero(~np.isfinite(stack).all(axis=(1, 2)))[0])
        raise PoseError(f"{what}: pose {bad} is not finite")
    if stack.shape[1] == 4:
        rows = np.abs(stack[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
        if (rows > 1e-9).any():
            bad = int(np.flatnonzero(rows > 1e-9)[0])
            raise PoseError(
                f"{what}: pose {bad} has last row {stack[bad, 3].tolist()}, expected [0, 0, 0, 1]"
            )
    rotations = stack[:, :3, :3]
    error = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rotations) if len(rotations) else np.empty(0)
    bad_rows = np.flatnonzero(
        (error > _ROTATION_TOLERANCE) | (np.abs(det - 1) > _ROTATION_TOLERANCE)
    )
    if len(bad_rows):
        bad = int(bad_rows[0])
        raise PoseError(
            f"{what}: pose {bad} has a 3x3 part that is not a rotation "
            f"(|R R^T - I| = {error[bad]:.3g}, det {det[bad]:.3g})"
        )
