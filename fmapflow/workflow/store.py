"""The Zarr store of a run: creation, completion markers, verification, raw node access.

What the store holds -- node paths, array names, dimensions, dtypes -- is defined in
:mod:`fmapflow.workflow.schema`; the public read API is :mod:`fmapflow.workflow.stored`.

Who writes what.  The driver creates the root, ``shapes`` and every group node of the
hierarchy before any task runs and is the only writer of metadata outside the task nodes.
A task writes only inside its own node: it first removes its old marker, then creates its
arrays (Zarr v3 array creation writes ``<node>/<name>/zarr.json`` and chunks and never
rewrites an existing parent group), and writes its marker ``_done`` last.  The marker holds
a SHA-256 digest of every array of the node; a node counts as finished only when the
marker exists *and* every digest matches, so a half-written, truncated or corrupted block is
redone instead of accepted (a missing chunk reads as the fill value, which is why existence
alone is not enough).  Every chunk also carries a CRC32C checksum (the ``crc32c`` codec).

Only numeric dtypes are stored; strings live in JSON attributes.  No pickles, no object
codecs.
"""

from __future__ import annotations

import hashlib
import json
import platform
import shutil
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from ..config import Config
from ..errors import InputError
from ..log import get_logger
from .schema import FORMAT, FORMAT_VERSION, READABLE_VERSIONS, NodeSpec

__all__ = ["MARKER", "RunStore", "digest", "open_task", "versions"]

MARKER = "_done"

log = get_logger("fmapflow.workflow.store")


def _compressors():
    return (ZstdCodec(level=3), Crc32cCodec())


def digest(a: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def versions() -> dict[str, str]:
    """Versions of the software a run depends on (saved in the store)."""

    def installed(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    out = {"python": platform.python_version()}
    for dist in ("fmapflow", "numpy", "scipy", "zarr", "dask", "distributed", "trimesh",
                 "cvxpy"):
        out[dist] = installed(dist)
    return out


class RunStore:
    """A run's Zarr store (see the module docstring for the layout).

    Parameters
    ----------
    path : str or Path
        Directory of the store (a local or shared file system path).
    mode : {"r", "r+"}
        Read-only (``status``, ``transfer``) or read-write (workers, the driver).
    """

    def __init__(self, path: str | Path, mode: str = "r"):
        self.path = Path(path)
        if not (self.path / "zarr.json").is_file():
            raise InputError(f"{self.path}: not a fmapflow store (no zarr.json)")
        try:
            self.root = zarr.open_group(str(self.path), mode=mode)
            meta = dict(self.root.attrs.get("fmapflow", {}))
        except Exception as exc:  # zarr raises several types for damaged metadata
            raise InputError(f"{self.path}: cannot open the store: {exc}") from exc
        if meta.get("format") != FORMAT:
            raise InputError(f"{self.path}: not a fmapflow run store")
        if meta.get("format_version") not in READABLE_VERSIONS:
            raise InputError(
                f"{self.path}: store format version {meta.get('format_version')} is not "
                f"supported (this fmapflow reads versions {READABLE_VERSIONS})"
            )
        self.meta = meta
        self._mode = mode

    # -- creation (driver) ---------------------------------------------------------------
    @classmethod
    def create(
        cls, path: str | Path, *, config: Config, inputs: dict[str, Any], overwrite: bool = False
    ) -> RunStore:
        """Create a new store, or open an existing one after checking it matches.

        Parameters
        ----------
        path : str or Path
        config : Config
        inputs : dict
            ``{"ids": [...], "paths": [...]}`` of every discovered input shape.
        overwrite : bool
            Delete an existing store first.

        Raises
        ------
        InputError
            The existing store was made with another configuration or other inputs.
        """
        path = Path(path)
        if path.exists() and overwrite:
            if (path / "zarr.json").is_file() or not any(path.iterdir()):
                shutil.rmtree(path)
            else:
                raise InputError(f"{path}: exists and is not a fmapflow store; not deleting it")
        if (path / "zarr.json").is_file():
            st = cls(path, mode="r+")
            st.check_matches(config, inputs)
            return st
        if path.exists() and any(path.iterdir()):
            raise InputError(f"{path}: exists, is not empty and is not a fmapflow store")
        root = zarr.open_group(str(path), mode="w")
        root.attrs["fmapflow"] = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "config": json.loads(config.to_json()),
            "versions": versions(),
            "inputs": inputs,
        }
        log.info("created store %s", path)
        return cls(path, mode="r+")

    def check_matches(self, config: Config, inputs: dict[str, Any]) -> None:
        """Refuse to resume with another configuration or other input files."""
        old = self.meta.get("config", {})
        new = json.loads(config.to_json())
        diff = [f"{k}: {old.get(k)!r} in the store, {new.get(k)!r} now"
                for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        if diff:
            raise InputError(
                f"{self.path}: the store was made with another configuration ("
                + "; ".join(diff)
                + "). Use the same options to resume, another --store, or --overwrite to "
                "start again."
            )
        old_in = self.meta.get("inputs", {})
        if list(old_in.get("ids", [])) != list(inputs.get("ids", [])):
            raise InputError(
                f"{self.path}: the store was made from other input shapes "
                f"({len(old_in.get('ids', []))} then, {len(inputs.get('ids', []))} now). "
                "Use another --store, or --overwrite to start again."
            )

    def set_meta(self, **items: Any) -> None:
        """Update root metadata (driver only, never while tasks run)."""
        meta = dict(self.root.attrs["fmapflow"])
        meta.update(items)
        self.root.attrs["fmapflow"] = meta
        self.meta = meta

    def ensure_groups(self, paths: list[str]) -> None:
        """Create group nodes (driver only), leaving existing ones alone."""
        for p in paths:
            if p not in self.root:
                self.root.require_group(p)

    # -- task nodes ----------------------------------------------------------------------
    def write_node(self, path: str, spec: NodeSpec, arrays: dict[str, np.ndarray],
                   attrs: dict[str, Any]) -> None:
        """Write a task's arrays (checked against the node's schema ``spec``), then its
        completion marker (last)."""
        arrays = {name: np.asarray(a) for name, a in arrays.items()}
        spec.check_complete(arrays)
        dims = {name: spec.dimension_names(name, a) for name, a in arrays.items()}
        node = self.root.require_group(path)
        if MARKER in node:
            del node[MARKER]
        digests = {}
        for name, a in arrays.items():
            if a.dtype.kind not in "biuf":
                raise TypeError(f"{path}/{name}: only numeric arrays are stored ({a.dtype})")
            node.create_array(
                name, shape=a.shape, dtype=a.dtype, chunks=_chunks(a),
                compressors=_compressors(), overwrite=True, fill_value=0,
                dimension_names=dims[name],
            )[...] = a
            digests[name] = digest(a)
        node.create_group(MARKER, attributes={"digests": digests, **jsonable(attrs)},
                          overwrite=True)

    def marker(self, path: str) -> dict[str, Any] | None:
        """The attributes of a node's completion marker, or None (not verified)."""
        try:
            return dict(self.root[f"{path}/{MARKER}"].attrs)
        except (KeyError, FileNotFoundError):
            return None
        except Exception as exc:  # damaged marker metadata
            log.warning("%s: unreadable completion marker (%s)", path, exc)
            return None

    def finished(self, path: str, *, verify: bool = True) -> dict[str, Any] | None:
        """The marker of a finished node, or None if it is absent, incomplete or corrupt."""
        m = self.marker(path)
        if m is None or "digests" not in m:
            return None
        if verify:
            for name, want in m["digests"].items():
                try:
                    got = digest(self.root[f"{path}/{name}"][...])
                except Exception as exc:  # truncated chunk, bad checksum, missing metadata
                    log.warning("%s/%s: unreadable (%s); the task will be redone", path, name, exc)
                    return None
                if got != want:
                    log.warning("%s/%s: content does not match its digest; the task will be "
                                "redone", path, name)
                    return None
        return m

    def read(self, path: str, *names: str) -> dict[str, np.ndarray]:
        """Arrays of a node."""
        try:
            return {n: self.root[f"{path}/{n}"][...] for n in names}
        except KeyError as exc:
            raise InputError(f"{self.path}: {path} has no array {exc}") from exc

    def read_rows(self, path: str, name: str, rows) -> np.ndarray:
        return self.root[f"{path}/{name}"][rows]

    # -- driver-owned arrays -------------------------------------------------------------
    def write_driver_array(self, path: str, spec: NodeSpec, a: np.ndarray) -> None:
        """Write a driver-owned array ``<group>/<name>`` of the schema ``spec``."""
        a = np.asarray(a)
        dims = spec.dimension_names(path.rsplit("/", 1)[-1], a)
        self.root.create_array(path, shape=a.shape, dtype=a.dtype, chunks=_chunks(a),
                               compressors=_compressors(), overwrite=True, fill_value=0,
                               dimension_names=dims)[...] = a

    def array_names(self, path: str) -> list[str]:
        """Names of the arrays of a node (sorted)."""
        try:
            return sorted(self.root[path].array_keys())
        except KeyError:
            return []

    def has(self, path: str) -> bool:
        return path in self.root


def open_task(store_path: str, node: str) -> tuple[RunStore, dict[str, Any] | None]:
    """A task's start: the store opened for writing, and the result the task returns at
    once (``status="skipped"``) when its node is already finished and verified."""
    store = RunStore(store_path, mode="r+")
    done = store.finished(node)
    if done is None:
        return store, None
    return store, {"status": "skipped", "node": node, **done.get("summary", {})}


def _chunks(a: np.ndarray) -> tuple[int, ...]:
    """One chunk per ~8 MB along the first axis (whole small arrays in one chunk)."""
    if a.ndim == 0:
        return ()
    row = max(1, int(np.prod(a.shape[1:], dtype=np.int64)) * a.dtype.itemsize)
    n = max(1, min(a.shape[0], (8 << 20) // row))
    return (n,) + tuple(max(1, s) for s in a.shape[1:])


def jsonable(obj: Any) -> Any:
    """Plain JSON types (numpy scalars and arrays converted)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj
