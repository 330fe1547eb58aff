"""Segment rectangles of a synthetic field, as the paper defines them: one per driven row
(corridor) plus the two headland extremities, so ``rows + 2`` segments (5-7 for 3-5 rows)."""

from __future__ import annotations

from pnpgap.training.synth.world import World

__all__ = ["segment_names", "segment_rectangles"]

Rectangle = tuple[float, float, float, float]


def segment_rectangles(world: World) -> list[Rectangle]:
    """``(xmin, xmax, ymin, ymax)`` per segment: corridors 0..R-1, then west and east headlands.

    Corridors span the row length between their two plant lines; headlands span the whole field
    width plus a margin, beyond the row ends (half-open intervals, see
    :func:`pnpgap_infer.layout.segment_labels_from_rectangles`).
    """
    length, depth = world.row_length_m, world.headland_m
    edges = world.corridor_edges
    rectangles: list[Rectangle] = [
        (0.0, length, float(edges[k]), float(edges[k + 1])) for k in range(world.num_rows)
    ]
    y_low, y_high = float(edges[0]) - depth, float(edges[-1]) + depth
    rectangles.append((-depth - 3.0, 0.0, y_low, y_high))
    rectangles.append((length, length + depth + 3.0, y_low, y_high))
    return rectangles


def segment_names(world: World) -> list[str]:
    """Human-readable names in label order (``row 1`` ... ``headland W``, ``headland E``)."""
    return [f"row {k + 1}" for k in range(world.num_rows)] + ["headland W", "headland E"]
