"""Exceptions raised by fmapflow.

Every error about user input names the offending file (or key) and the reason, so a user
running thousands of shapes can find and fix the bad one without reading a traceback.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["FmapflowError", "ShapeError", "InputError", "SolverError"]


class FmapflowError(Exception):
    """Base class of all fmapflow errors."""


class ShapeError(FmapflowError):
    """A shape file cannot be used: unreadable, empty, non-finite, degenerate, ...

    Parameters
    ----------
    path : str or Path or None
        The file the shape came from (None for in-memory arrays).
    reason : str
        Human-readable reason, e.g. ``"mesh has no faces"``.
    """

    def __init__(self, path: str | Path | None, reason: str):
        self.path = None if path is None else str(path)
        self.reason = reason
        where = self.path if self.path is not None else "<in-memory mesh>"
        super().__init__(f"{where}: {reason}")


class InputError(FmapflowError, ValueError):
    """Malformed non-mesh input (correspondence files, manifests, options)."""


class SolverError(FmapflowError):
    """A numerical solver failed in a way the caller should know about."""
