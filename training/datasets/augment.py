"""Training augmentation in torch, applied per batch on the training device.

Paper Sec. IV-C: scans are "randomly rotated around the z-axis". By default we draw a continuous
angle in [0, 2 pi); the authors' code draws from {0, pi, pi/2, -pi/2, pi} (180 degrees twice as
often), available as ``"authors"``. Points are also put in random order (the network is
permutation invariant; shuffling keeps BatchNorm statistics from seeing a sensor order).
"""

from __future__ import annotations

import math

import torch

__all__ = ["AUTHORS_ANGLES", "ROTATIONS", "augment_points", "random_z_rotation", "shuffle_points"]

AUTHORS_ANGLES = (0.0, math.pi, math.pi / 2, -math.pi / 2, math.pi)
ROTATIONS = ("continuous", "authors", "none")


def random_z_rotation(points: torch.Tensor, mode: str, generator: torch.Generator) -> torch.Tensor:
    """Rotate each cloud of ``points`` (B, N, 3) about z by its own random angle."""
    if mode == "none":
        return points
    b = points.shape[0]
    if mode == "continuous":
        angles = torch.rand(b, generator=generator) * (2 * math.pi)
    elif mode == "authors":
        choice = torch.randint(len(AUTHORS_ANGLES), (b,), generator=generator)
        angles = torch.tensor(AUTHORS_ANGLES)[choice]
    else:
        raise ValueError(f"unknown rotation {mode!r}; choose one of {', '.join(ROTATIONS)}")
    cos, sin = torch.cos(angles), torch.sin(angles)
    zeros, ones = torch.zeros(b), torch.ones(b)
    # Row-vector convention: p' = p @ R^T with R = [[c, -s, 0], [s, c, 0], [0, 0, 1]].
    rot_t = torch.stack(
        [
            torch.stack([cos, sin, zeros], 1),
            torch.stack([-sin, cos, zeros], 1),
            torch.stack([zeros, zeros, ones], 1),
        ],
        dim=1,
    ).to(device=points.device, dtype=points.dtype)  # (B, 3, 3) = R^T
    return torch.bmm(points, rot_t)


def shuffle_points(points: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random point order per cloud: (B, N, 3) -> (B, N, 3)."""
    b, n, c = points.shape
    order = torch.argsort(torch.rand(b, n, generator=generator), dim=1).to(points.device)
    return torch.gather(points, 1, order.unsqueeze(-1).expand(b, n, c))


def augment_points(
    points: torch.Tensor, *, rotation: str, shuffle: bool, generator: torch.Generator
) -> torch.Tensor:
    """Both augmentations; ``generator`` is a CPU generator so runs are reproducible per seed."""
    points = random_z_rotation(points, rotation, generator)
    return shuffle_points(points, generator) if shuffle else points
