"""Torch models: PointNetPGAP, its SLC head and the compared models."""

from .pgap_net import PGAPNet
from .place_model import PlaceModel
from .slc_head import SLCHead

__all__ = ["PGAPNet", "PlaceModel", "SLCHead"]
