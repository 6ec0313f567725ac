"""The exception hierarchy: one base class, and one subclass per kind of failure a user can act on.

Every message says what is wrong, where (file, field, table) and what to do next.
The CLI maps :class:`InputError` to exit status 2 and any other :class:`GrabdataError`
to exit status 1.
"""

from __future__ import annotations


class GrabdataError(Exception):
    """Base class of every error grabdata raises on purpose."""


class InputError(GrabdataError, ValueError):
    """The user's input (a file, a path, an argument) cannot be used as it is."""


class SchemaError(GrabdataError, ValueError):
    """A table does not match its schema; the message lists every mismatch."""


class SchemaVersionError(SchemaError):
    """A file was written with a schema version this grabdata cannot read."""


class StoreError(GrabdataError):
    """The dataset root is inconsistent, locked, or would be left inconsistent."""
