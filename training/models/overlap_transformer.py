"""OverlapTransformer (Ma et al., RA-L 2022): 2-D projection, height-only CNN, transformer, NetVLAD.

The model takes the contract's points (B, N, 3) and builds its image inside ``forward``, so it
trains and is timed like the other models. Two projections:

* ``"range"`` (OverlapNet/OverlapTransformer, the KITTI model): spherical projection, 1 channel,
  64 x 900 with fov +3 / -25 deg (an HDL-64) unless a ``sensor`` or explicit geometry is given;
  max range 50 m, the nearest return wins, empty pixels -1;
* ``"bev"`` (what the PointNetPGAP authors' factory feeds it: 3 x 256 x 256): a bird's-eye
  image scaled to each scan's own x/y extent, channels [height of the highest point per cell,
  density min(1, log(count + 1) / log 64), intensity], each mapped to 0..255 and truncated as
  their uint8 images are. The contract drops intensity, so that channel is all zeros.

Architecture (paper Sec. III-B, Fig. 2, and the authors' code):

* 11 convolutions with (k, 1) kernels that only shrink the image height to 1, no BN, ReLU:
  C-16 (5,1)/1, 16-32 (3,1)/2, 32-64 (3,1)/2, 64-64 (3,1)/2, 64-128 (2,1)/2, then six
  128-128 (1,1)/2 layers (any height from 27 to 1050 rows ends at 1); every image column is
  processed on its own;
* 1x1 conv 128 -> 256 + ReLU, one transformer encoder layer (d 256, 4 heads, FFN 1024, no
  dropout, no positional encoding), concatenation [conv, transformer] (512), 1x1 conv -> 1024 +
  ReLU, L2 over channels;
* NetVLAD over the column features (64 clusters, a learnt assignment bias instead of BN), FC to
  256, BatchNorm (``bn2``, always applied), context gating with a bias, L2.

Without positional encoding every step after the projection treats the columns as a set, so
with the range projection the descriptor is invariant to a yaw rotation by whole columns.

Layers that the authors' class builds but never calls (bn1-bn11, bnLast1/2, linear1-3, bnl1-3,
the 29.49 M ``Linear(128*900, 256)``) are left out; see ``REFERENCE_PARAMS`` and
``UNUSED_REFERENCE_LAYERS``.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "PROJECTIONS",
    "REFERENCE_PARAMS",
    "UNUSED_REFERENCE_LAYERS",
    "OverlapTransformer",
    "bev_image",
    "range_image",
    "sensor_range_geometry",
    "sequence_sensor",
]

# Parameter count of the authors' class as built by the PointNetPGAP factory (BEV, 3 channels),
# including the unused layers below.
REFERENCE_PARAMS = 48_151_440

# Layers of the authors' featureExtracter that its forward never calls, with their parameter
# counts (weights + biases; BatchNorm: weight + bias).
UNUSED_REFERENCE_LAYERS: dict[str, int] = {
    "linear (Linear 128*900 -> 256)": 128 * 900 * 256 + 256,
    "linear1 (Linear 256 -> 256)": 256 * 256 + 256,
    "linear2 (Linear 256 -> 256)": 256 * 256 + 256,
    "linear3 (Linear 256 -> 256)": 256 * 256 + 256,
    "bn1 (BatchNorm2d 16)": 2 * 16,
    "bn2 (BatchNorm2d 32)": 2 * 32,
    "bn3 (BatchNorm2d 64)": 2 * 64,
    "bn4 (BatchNorm2d 64)": 2 * 64,
    **{f"bn{i} (BatchNorm2d 128)": 2 * 128 for i in range(5, 12)},
    "bnLast1 (BatchNorm2d 256)": 2 * 256,
    "bnLast2 (BatchNorm2d 1024)": 2 * 1024,
    "bnl1 (BatchNorm2d 256)": 2 * 256,
    "bnl2 (BatchNorm2d 256)": 2 * 256,
    "bnl3 (BatchNorm2d 256)": 2 * 256,
}

PROJECTIONS = ("range", "bev")
# Default (height, width) per projection: the KITTI range image, the authors' BEV.
_DEFAULT_SIZE = {"range": (64, 900), "bev": (256, 256)}
_CHANNELS = {"range": 1, "bev": 3}
# The KITTI HDL-64 field of view used by OverlapNet/OverlapTransformer.
_KITTI_FOV_DEG = (3.0, -25.0)

# (out_channels, kernel height, stride height) of the 11 height-compressing convolutions.
_CONV_LAYERS = (
    (16, 5, 1),
    (32, 3, 2),
    (64, 3, 2),
    (64, 3, 2),
    (128, 2, 2),
    *((128, 1, 2),) * 6,
)


def _stack_height(height: int) -> int:
    """Rows left after the convolution stack (0: the image is too short for it)."""
    for _, kernel, stride in _CONV_LAYERS:
        height = (height - kernel) // stride + 1
        if height < 1:
            return 0
    return height


def sensor_range_geometry(sensor: str) -> dict[str, float | int]:
    """Range-image rows and vertical field of view that suit a named sensor.

    The field of view spans the sensor's beam elevations plus half a mean beam spacing on each
    side (a solid-state unit: its circular field of view). The rows are as fine as the closest
    pair of beams, so every beam keeps its own row (a uniform sensor: one row per beam), and
    multiplied until the convolution stack accepts them (at least 27); a solid-state unit gets 64.

    Returns:
        {"height": rows, "fov_up_deg": ..., "fov_down_deg": ...}.

    Raises:
        ValueError: an unknown sensor name (the valid ones are listed).
    """
    from pnpgap.training.synth.sensors import SENSORS

    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    model = SENSORS[sensor].model
    if model.pattern != "spinning" or model.num_beams < 2:
        half = (model.fov_deg or 2.0 * max(abs(e) for e in model.elevations_deg)) / 2.0
        return {"height": 64, "fov_up_deg": half, "fov_down_deg": -half}
    elevations = sorted(model.elevations_deg)
    margin = (elevations[-1] - elevations[0]) / (len(elevations) - 1) / 2.0
    fov_up, fov_down = elevations[-1] + margin, elevations[0] - margin
    closest = min(b - a for a, b in itertools.pairwise(elevations))
    rows = max(len(elevations), math.ceil((fov_up - fov_down) / closest - 0.1))
    rows *= math.ceil(27 / rows)
    return {
        "height": min(rows, 1050),
        "fov_up_deg": round(fov_up, 4),
        "fov_down_deg": round(fov_down, 4),
    }


def sequence_sensor(root: str | Path) -> str | None:
    """The sensor a sequence states in its metadata (``synth_info.json``), else None."""
    root = Path(root)
    for folder in (root, root / "extracted"):
        info = folder / "synth_info.json"
        if info.is_file():
            try:
                sensor = json.loads(info.read_text(encoding="utf-8"))["config"]["sensor"]
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise ValueError(f"{info}: expected JSON with config.sensor: {err}") from err
            return str(sensor) if sensor is not None else None
    return None


def range_image(
    points: torch.Tensor,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    max_range_m: float,
) -> torch.Tensor:
    """Spherical projection, vectorised over the batch: (B, N, 3) -> (B, 1, height, width).

    Each pixel keeps the smallest range that falls in it (what sorting by decreasing range and
    overwriting does in the authors' numpy code); pixels with no return hold -1. Points with
    range 0 or >= ``max_range_m`` are dropped.
    """
    b = points.shape[0]
    x, y, z = points.unbind(dim=-1)
    depth = torch.linalg.vector_norm(points, dim=-1)  # (B, N)
    valid = (depth > 0) & (depth < max_range_m)
    safe_depth = torch.where(valid, depth, torch.ones_like(depth))
    yaw = -torch.atan2(y, x)
    pitch = torch.asin(torch.clamp(z / safe_depth, -1.0, 1.0))
    fov_down = math.radians(fov_down_deg)
    fov = math.radians(fov_up_deg) - fov_down
    col = torch.floor(0.5 * (yaw / math.pi + 1.0) * width).clamp(0, width - 1)
    row = torch.floor((1.0 - (pitch - fov_down) / fov) * height).clamp(0, height - 1)
    pixels = height * width
    batch_offset = torch.arange(b, device=points.device).unsqueeze(1) * pixels
    flat = (batch_offset + (row * width + col).long()).reshape(-1)
    # Invalid points go to one extra dump slot that is cut off afterwards.
    flat = torch.where(valid.reshape(-1), flat, torch.full_like(flat, b * pixels))
    image = torch.full((b * pixels + 1,), math.inf, dtype=points.dtype, device=points.device)
    image = image.scatter_reduce(0, flat, depth.reshape(-1), reduce="amin", include_self=True)
    image = image[: b * pixels]
    image = torch.where(torch.isinf(image), torch.full_like(image, -1.0), image)
    return image.reshape(b, 1, height, width)


def bev_image(points: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The authors' BEV projection, vectorised: (B, N, 3) -> (B, 3, height, width).

    Rows bin x and columns bin y, with cell sizes (max - min) / size of each scan's own extent
    and the origin at the image centre (``floor(x / cell) + size / 2``, clipped to the image).
    Channels: the highest point of a cell as (z - z_min) / (z_max - z_min) * 255, the density
    min(1, log(count + 1) / log 64) * 255, and intensity (zeros: the contract drops it); every
    value truncated to an integer as the authors' uint8 images are, empty cells 0.
    """
    b = points.shape[0]
    x, y, z = points.unbind(dim=-1)
    tiny = torch.finfo(points.dtype).tiny

    def extent(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = values.amin(dim=1, keepdim=True)
        return low, (values.amax(dim=1, keepdim=True) - low).clamp_min(tiny)

    _, span_x = extent(x)
    _, span_y = extent(y)
    z_min, span_z = extent(z)
    row = (torch.floor(x / (span_x / height)) + height / 2).clamp(0, height - 1)
    col = (torch.floor(y / (span_y / width)) + width / 2).clamp(0, width - 1)
    pixels = height * width
    batch_offset = torch.arange(b, device=points.device).unsqueeze(1) * pixels
    flat = (batch_offset + (row * width + col).long()).reshape(-1)
    top = torch.full((b * pixels,), -math.inf, dtype=points.dtype, device=points.device)
    top = top.scatter_reduce(0, flat, z.reshape(-1), reduce="amax", include_self=True)
    counts = torch.zeros((b * pixels,), dtype=points.dtype, device=points.device)
    counts = counts.scatter_add(0, flat, torch.ones_like(z).reshape(-1))
    top = top.reshape(b, pixels)
    occupied = counts.reshape(b, pixels) > 0
    level = torch.floor((top - z_min) / span_z * 255.0)
    height_map = torch.where(occupied, level, torch.zeros_like(level))
    density = torch.clamp(torch.log(counts.reshape(b, pixels) + 1.0) / math.log(64.0), max=1.0)
    density_map = torch.floor(density * 255.0)
    intensity_map = torch.zeros_like(density_map)
    return torch.stack([height_map, density_map, intensity_map], dim=1).reshape(b, 3, height, width)


class _ContextGating(nn.Module):
    """y * sigmoid(y W + b): the gating of NetVLADLoupe(add_batch_norm=False)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bias = nn.Parameter(torch.randn(dim) / math.sqrt(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, d) -> (B, d)
        return x * torch.sigmoid(x @ self.weight + self.bias)


class _NetVLAD(nn.Module):
    """NetVLADLoupe(add_batch_norm=False) as the authors build it for OverlapTransformer.

    ``add_batch_norm=False`` replaces the BatchNorm of the assignments and of the gating with
    learnt biases, but the BatchNorm after the FC compression (``bn2``) is always applied.
    """

    def __init__(self, feature_dim: int, clusters: int, output_dim: int) -> None:
        super().__init__()
        scale = 1.0 / math.sqrt(feature_dim)
        self.clusters = clusters
        self.cluster_weights = nn.Parameter(torch.randn(feature_dim, clusters) * scale)
        self.cluster_bias = nn.Parameter(torch.randn(clusters) * scale)
        self.centroids = nn.Parameter(torch.randn(1, feature_dim, clusters) * scale)
        self.hidden_weights = nn.Parameter(torch.randn(clusters * feature_dim, output_dim) * scale)
        self.output_bn = nn.BatchNorm1d(output_dim)
        self.gating = _ContextGating(output_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, S, D) -> (B, out)
        b, _, d = features.shape
        assignment = torch.softmax(features @ self.cluster_weights + self.cluster_bias, dim=-1)
        vlad = torch.bmm(features.transpose(1, 2), assignment)  # (B, D, K)
        vlad = vlad - assignment.sum(dim=1, keepdim=True) * self.centroids
        vlad = F.normalize(vlad, p=2.0, dim=1)
        vlad = F.normalize(vlad.reshape(b, d * self.clusters), p=2.0, dim=1)
        gated: torch.Tensor = self.gating(self.output_bn(vlad @ self.hidden_weights))
        return gated


class OverlapTransformer(nn.Module):
    """OverlapTransformer: (B, N, 3) points -> (B, descriptor_dim) unit descriptors.

    Args:
        descriptor_dim: output size (paper: 256).
        projection: "range" (spherical range image, 1 channel) or "bev" (the authors'
            3-channel bird's-eye image).
        height, width: image size; ``None``: 64 x 900 (range) or 256 x 256 (bev), or the
            sensor's rows. The convolution stack needs 27 to 1050 rows.
        fov_up_deg, fov_down_deg: vertical field of view of the range projection; ``None``:
            the sensor's, else the KITTI HDL-64 +3 / -25 deg.
        max_range_m: returns at or beyond this range are dropped (range projection).
        clusters: NetVLAD clusters (64).
        feature_dim: channels entering NetVLAD (1024).
        sensor: a sensor name of ``pnpgap synth`` (e.g. "vlp-32c", see
            :func:`sequence_sensor` for a sequence's own); sets the range image's rows and
            field of view where they are not given.
    """

    def __init__(
        self,
        descriptor_dim: int = 256,
        height: int | None = None,
        width: int | None = None,
        fov_up_deg: float | None = None,
        fov_down_deg: float | None = None,
        max_range_m: float = 50.0,
        clusters: int = 64,
        feature_dim: int = 1024,
        projection: str = "range",
        sensor: str | None = None,
    ) -> None:
        super().__init__()
        if projection not in PROJECTIONS:
            raise ValueError(
                f"unknown projection {projection!r}; choose one of {', '.join(PROJECTIONS)}"
            )
        geometry: dict[str, float | int] = {}
        if sensor is not None:
            if projection != "range":
                raise ValueError("sensor sets the range image geometry; use projection='range'")
            geometry = sensor_range_geometry(sensor)
        default_height, default_width = _DEFAULT_SIZE[projection]
        height = int(geometry.get("height", default_height)) if height is None else height
        width = default_width if width is None else width
        if fov_up_deg is None:
            fov_up_deg = float(geometry.get("fov_up_deg", _KITTI_FOV_DEG[0]))
        if fov_down_deg is None:
            fov_down_deg = float(geometry.get("fov_down_deg", _KITTI_FOV_DEG[1]))
        if _stack_height(height) != 1:
            raise ValueError(
                f"height must be 27 to 1050 rows (the conv stack reduces them to 1), got {height}"
            )
        if width < 1 or descriptor_dim < 1 or clusters < 1 or feature_dim < 1:
            raise ValueError("width, descriptor_dim, clusters and feature_dim must be >= 1")
        if not fov_up_deg > fov_down_deg:
            raise ValueError(f"fov_up_deg ({fov_up_deg}) must exceed fov_down_deg ({fov_down_deg})")
        if max_range_m <= 0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m}")
        self.descriptor_dim = descriptor_dim
        self.projection = projection
        self.height = height
        self.width = width
        self.fov_up_deg = fov_up_deg
        self.fov_down_deg = fov_down_deg
        self.max_range_m = max_range_m
        self.clusters = clusters
        self.feature_dim = feature_dim
        convs: list[nn.Module] = []
        channels = _CHANNELS[projection]
        for out_channels, kernel, stride in _CONV_LAYERS:
            convs += [
                nn.Conv2d(channels, out_channels, (kernel, 1), stride=(stride, 1), bias=False),
                nn.ReLU(),
            ]
            channels = out_channels
        self.encoder = nn.Sequential(*convs)
        self.expand = nn.Conv2d(channels, 256, 1, bias=False)
        self.transformer = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(
                d_model=256, nhead=4, dim_feedforward=1024, dropout=0.0, batch_first=True
            ),
            num_layers=1,
            enable_nested_tensor=False,
        )
        self.fuse = nn.Conv2d(512, feature_dim, 1, bias=False)
        self.netvlad = _NetVLAD(feature_dim, clusters, descriptor_dim)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> image (B, C, height, width): the preprocessing, timed on its own."""
        if self.projection == "bev":
            return bev_image(points, self.height, self.width)
        return range_image(
            points, self.height, self.width, self.fov_up_deg, self.fov_down_deg, self.max_range_m
        )

    def forward_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B, C, height, W) image -> (B, descriptor_dim) unit descriptors (the network)."""
        columns = self.encoder(image)  # (B, 128, 1, W)
        columns = F.relu(self.expand(columns))  # (B, 256, 1, W)
        tokens = columns.squeeze(2).transpose(1, 2)  # (B, W, 256)
        attended = self.transformer(tokens).transpose(1, 2).unsqueeze(2)  # (B, 256, 1, W)
        fused = F.relu(self.fuse(torch.cat([columns, attended], dim=1)))  # (B, 1024, 1, W)
        fused = F.normalize(fused, p=2.0, dim=1)
        pooled = self.netvlad(fused.squeeze(2).transpose(1, 2))  # (B, W, 1024) -> (B, d)
        return F.normalize(pooled, p=2.0, dim=-1, eps=1e-12)

    forward_range_image = forward_image  # the name before the BEV projection existed

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points: (B, N, 3) float32 -> descriptors (B, descriptor_dim), unit L2 norm."""
        return self.forward_image(self.project(points))

    def hparams(self) -> dict[str, object]:
        """Constructor arguments, saved in checkpoints so a model rebuilds without guessing
        (the sensor is stored as the geometry it gave)."""
        return {
            "descriptor_dim": self.descriptor_dim,
            "projection": self.projection,
            "height": self.height,
            "width": self.width,
            "fov_up_deg": self.fov_up_deg,
            "fov_down_deg": self.fov_down_deg,
            "max_range_m": self.max_range_m,
            "clusters": self.clusters,
            "feature_dim": self.feature_dim,
        }
