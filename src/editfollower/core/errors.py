"""Exceptions with messages a user can act on.

Every error about input data names the file (or event) and the problem in one sentence; the CLI prints the
message alone, without a traceback.
"""

from __future__ import annotations

from pathlib import Path


class EditFollowerError(Exception):
    """Base class of every error this package raises on purpose."""


class DataError(EditFollowerError, ValueError):
    """Input data that cannot be used: a missing column, NaN, a wrong unit, a corrupt or truncated file."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class NoEventsError(DataError):
    """A source was read correctly but no event satisfies the extraction criteria."""


class SchemaError(DataError):
    """A file written by another version of this package, or not by this package at all."""


class MissingDependencyError(EditFollowerError, ImportError):
    """An optional dependency (an extra such as ``[waymo]``) of the requested feature is not installed."""


class OutputError(DataError):
    """An output path that cannot be written as asked: a directory where a file is wanted (or the reverse), a
    parent that is a file or cannot be written, a device, FIFO or socket, an input, or one another process
    writes now. A DataError, so that the store's output check (which raised one) keeps its type."""
