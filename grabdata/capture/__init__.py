"""Synthetic capture: subjects grasping objects, written as Vicon-like C3D files with their ground truth.

    >>> from grabdata.capture import generate_session
    >>> summary = generate_session("session", subjects=1, objects=["mug"], seconds=3)
    >>> # session/s1/mug_use_1.c3d …, session/truth/ (a grabdata root)

Modules: :mod:`~grabdata.capture.motions` (the four intents of S.6 as motion
scripts), :mod:`~grabdata.capture.markers` (virtual marker sets),
:mod:`~grabdata.capture.noise` (S.8 noise and camera occlusion),
:mod:`~grabdata.capture.session` (the generator and writer). Importing this
package is light: the heavy modules load on first use.
"""

from __future__ import annotations

import importlib

__all__ = ["generate_session", "make_subject", "script_motion", "virtual_markers", "apply_noise", "SessionSummary"]

_WHERE = {
    "generate_session": "session",
    "make_subject": "session",
    "SessionSummary": "session",
    "script_motion": "motions",
    "virtual_markers": "markers",
    "apply_noise": "noise",
}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"grabdata.capture.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'grabdata.capture' has no attribute {name!r}")
