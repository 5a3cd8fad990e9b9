"""Safe reading of user-supplied files: one place that refuses pickles and names the file."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["read_npz", "require_keys"]


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of a plain ``numpy.savez`` file, never unpickling anything.

    Raises
    ------
    InputError
        Naming the file: missing, not a zip archive (numpy would otherwise try to unpickle
        it), object arrays (pickles), or otherwise unreadable.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise InputError(f"{path}: not a readable .npz file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as exc:
        raise InputError(
            f"{path}: cannot read as a plain .npz (object arrays are refused): {exc}"
        ) from None
    except Exception as exc:
        raise InputError(f"{path}: not a readable .npz file ({exc})") from None


def require_keys(data: dict, keys, path: str | Path) -> None:
    """Raise InputError naming ``path`` if any of ``keys`` is missing from ``data``."""
    missing = [k for k in keys if k not in data]
    if missing:
        raise InputError(f"{path}: missing key(s) {missing} (found {sorted(data)})")
