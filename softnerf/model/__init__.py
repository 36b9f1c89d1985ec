"""Encoders, fields and the `SelfModel` plug-in."""

from softnerf.model.encoders import HashGrid, PositionalEncoding
from softnerf.model.fields import KinematicSDFField, TRBSTField
from softnerf.model.selfmodel import SelfModel

__all__ = ["HashGrid", "KinematicSDFField", "PositionalEncoding", "SelfModel", "TRBSTField"]
