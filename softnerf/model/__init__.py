"""Encoders, fields, the methods (one class each) and the `SelfModel` plug-in."""

from softnerf.model.encoders import HashGrid, PositionalEncoding
from softnerf.model.fields import KinematicSDFField
from softnerf.model.methods import METHODS, TRBST, SelfModelNet, SoftNeRF, TRBSTField, make_network
from softnerf.model.selfmodel import SelfModel

__all__ = [
    "METHODS",
    "TRBST",
    "HashGrid",
    "KinematicSDFField",
    "PositionalEncoding",
    "SelfModel",
    "SelfModelNet",
    "SoftNeRF",
    "TRBSTField",
    "make_network",
]
