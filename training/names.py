"""Registry names that torch-free code needs too (CLI choices, configs, benchmarks).

The one source of the model and aggregator names: ``models.registry`` and
``models.aggregators`` check their builders against these tuples, so a name cannot be added in
one place and forgotten in another. Importing this module loads no torch.
"""

from __future__ import annotations

__all__ = ["AGGREGATORS", "MODEL_KINDS"]

#: Descriptor networks of ``models.registry``: PointNetPGAP and the compared models.
MODEL_KINDS = ("pgap", "pointnetvlad", "overlap_transformer", "logg3d")

#: Global aggregators of ``models.aggregators``; "gap+pfi" is PointNetPGAP's own.
AGGREGATORS = ("gap+pfi", "gap", "pfi", "gem", "mac")
