"""Plain result files of a run: pickle-free NPZ and point-map CSV writers.

The files :meth:`~fmapflow.workflow.stored.StoredNetwork.export_pair` and
:meth:`~fmapflow.workflow.stored.StoredNetwork.export_shape` write (and ``fmapflow export``,
:mod:`fmapflow.apps.export`).  An NPZ holds numeric and plain string arrays only, so
``numpy.load(path, allow_pickle=False)`` (or :func:`fmapflow.io.read_npz`) reads it in any
language's NPZ reader; files appear whole (written beside, then renamed).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["PLAIN_KINDS", "pair_stem", "write_plain_npz", "write_pointmap_csv"]

#: numpy dtype kinds an exported NPZ may hold: bool, (unsigned) int, float, complex, str.
PLAIN_KINDS = "biufcUS"

CSV_HEADER = "source_vertex,target_vertex"


def pair_stem(source: str, target: str) -> str:
    """``<source>__<target>``: the file name (without suffix) of a pair's files."""
    return f"{source}__{target}"


def _replace(tmp: Path, path: Path) -> Path:
    os.replace(tmp, path)
    return path


def write_plain_npz(path: str | Path, arrays: dict) -> Path:
    """``numpy.savez`` of ``arrays`` (uncompressed), refusing anything that would pickle.

    Raises
    ------
    InputError
        An array of another kind than :data:`PLAIN_KINDS` (object arrays, records).
    """
    path = Path(path)
    plain = {}
    for name, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.kind not in PLAIN_KINDS or a.dtype.names is not None:
            raise InputError(f"{path}: {name!r} is a {a.dtype} array, not numeric or str "
                             "(it would need a pickle)")
        plain[str(name)] = a
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as fh:
        np.savez(fh, **plain)
    return _replace(tmp, path)


def write_pointmap_csv(path: str | Path, pointmap) -> Path:
    """``source_vertex,target_vertex`` rows, one per source file vertex (target -1: the
    source vertex was removed by cleaning)."""
    path = Path(path)
    pm = np.asarray(pointmap, dtype=np.int64).ravel()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    rows = np.column_stack([np.arange(pm.size, dtype=np.int64), pm])
    with open(tmp, "w", newline="") as fh:
        fh.write(CSV_HEADER + "\n")
        if pm.size:
            np.savetxt(fh, rows, fmt="%d", delimiter=",")
    return _replace(tmp, path)
