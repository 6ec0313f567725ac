"""Articulated models: rotations and skinning (``lbs``), the open hand (``hand``), the open body (``body``),
loaders for licensed MANO / SMPL-X files (``adapters``), GRAB part ids (``parts``)."""

from .hand import HandModel, HandOutput
from .parts import CONTACT_IDS

__all__ = ["HandModel", "HandOutput", "CONTACT_IDS"]
