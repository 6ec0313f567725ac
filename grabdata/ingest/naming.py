"""Sequence identity from GRAB-style paths: ``s1/mug_pass_1.c3d`` → subject s1, object mug, intent pass, repetition 1.

GRAB names files ``<subject>/<object>_<action>[_<repetition>].c3d``. The action is
one of the four intents of S.6 (``pass``, ``lift``, ``offhand``) or a verb of use
(``drink``, ``toast``, ``inspect`` …), which maps to the intent ``use`` and is kept
as the action. Objects are matched against the catalog's names, longest first, so
``cubelarge_lift`` is the object ``cubelarge``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from grabdata.errors import InputError

__all__ = ["INTENTS", "SequenceIdentity", "infer_identity", "check_key"]

INTENTS = ("use", "pass", "lift", "offhand")
UNKNOWN = "unknown"
_SUBJECT_DIR = re.compile(r"^s\d+$", re.IGNORECASE)
_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # safe in a hive partition folder and a file name
_ACTION_ALIASES = {"off-hand": "offhand", "off_hand": "offhand", "offhandpass": "offhand", "handoff": "offhand"}


@dataclass(frozen=True)
class SequenceIdentity:
    """Who did what with which object: the hive partition keys of a sequence, and its id."""

    subject: str
    object: str
    intent: str
    action: str
    repetition: int

    @property
    def sequence(self) -> str:
        return f"{self.subject}_{self.object}_{self.action}_{self.repetition}"


def check_key(kind: str, value: str, origin: str) -> str:
    if not _KEY.match(value):
        raise InputError(f"{origin}: {kind} {value!r} must be letters, digits, '_', '.', '-' (it names folders); pass --{kind} to set it")
    return value


def _object_names() -> tuple[str, ...]:
    from grabdata.objects.names import OBJECT_NAMES

    return OBJECT_NAMES


def infer_identity(
    path: str | Path,
    *,
    subject: str | None = None,
    object: str | None = None,
    intent: str | None = None,
) -> SequenceIdentity:
    """Subject, object, intent, action and repetition of the C3D file at ``path``.

    Explicit arguments win over what the path says. What the path cannot tell
    becomes ``unknown``.
    """
    path = Path(path)
    stem = path.stem
    parts = [p for p in re.split(r"[_\s]+", stem) if p]
    repetition = 1
    if len(parts) > 1 and parts[-1].isdigit():
        repetition = int(parts.pop())
    lowered = "_".join(parts).lower()

    found_subject = None
    if parts and _SUBJECT_DIR.match(parts[0]):  # s1_mug_pass_1.c3d
        found_subject = parts.pop(0)
        lowered = "_".join(parts).lower()
    elif _SUBJECT_DIR.match(path.parent.name):
        found_subject = path.parent.name

    found_object = None
    for name in sorted(_object_names(), key=len, reverse=True):
        if lowered == name or lowered.startswith(name + "_"):
            found_object = name
            lowered = lowered[len(name) + 1 :]
            break
    if found_object is None and parts:
        found_object, lowered = parts[0].lower(), "_".join(parts[1:]).lower()

    action = _ACTION_ALIASES.get(lowered, lowered) or UNKNOWN
    found_intent = action if action in INTENTS else ("use" if action != UNKNOWN else UNKNOWN)

    ident = SequenceIdentity(
        subject=subject or found_subject or UNKNOWN,
        object=object or found_object or UNKNOWN,
        intent=intent or found_intent,
        action=action if action != UNKNOWN or not intent else intent,
        repetition=repetition,
    )
    if ident.intent not in INTENTS + (UNKNOWN,):
        raise InputError(f"{path}: intent {ident.intent!r} is not one of {', '.join(INTENTS)}")
    for kind in ("subject", "object", "intent", "action"):
        check_key(kind, getattr(ident, kind), str(path))
    return ident
