"""Errors and the warning of the data pipeline.

Bad input (unreadable / empty / NaN / zero-area / non-manifold meshes, samples with fewer than
two parts, split-file lines that match no folder) is skipped with one :class:`DataWarning` per
dataset and counted in ``dataset.skipped``; ``strict=True`` raises the matching
:class:`DataError` subclass instead. :class:`LayoutError` (the root itself is unusable) is
always raised.
"""
from __future__ import annotations

__all__ = ["DataError", "MeshError", "PartCountError", "SplitEntryError", "LayoutError", "DataWarning"]


class DataError(Exception):
    """Base class of data problems; ``path`` names the offending file or folder."""

    reason = "data_error"

    def __init__(self, message: str, path=None):
        super().__init__(message)
        self.path = None if path is None else str(path)


class MeshError(DataError):
    """A fragment file is unreadable, empty, has NaN/inf coordinates, zero area or
    non-manifold edges. ``reason`` is one of those words."""

    def __init__(self, message: str, path=None, reason: str = "mesh"):
        super().__init__(message, path)
        self.reason = reason


class PartCountError(DataError):
    """A sample folder holds fewer than two parts (or misses an NSM part)."""

    reason = "part_count"


class SplitEntryError(DataError):
    """A split-file line matches no folder, or a folder without samples."""

    reason = "split_entry"


class LayoutError(DataError):
    """The dataset root itself is unusable (no split file, no samples); always raised."""

    reason = "layout"


class DataWarning(UserWarning):
    """Emitted once per dataset when samples were skipped."""
