"""The error base class: every error DexKnot raises about the user's data, params or setup.

A stage catches :class:`DexKnotError` and ends with one readable message (exit code 1), so
each subclass names the file, the field and what was expected. Subclasses also derive from
the builtin that fits (``ValueError`` for bad input, ``RuntimeError`` for a failed step), so
callers that catch those keep working.
"""


class DexKnotError(Exception):
    """Base of every DexKnot error a user can act on."""


class CheckpointError(DexKnotError, ValueError):
    """A checkpoint (encoder or policy) that cannot be read, or one of another architecture."""
