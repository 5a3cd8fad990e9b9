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

Two checks of a finished node (:meth:`RunStore.check`).  The cheap one (``fmapflow status``,
the driver before it submits) reads no array data: the marker also records the byte size of
every file of every array (``zarr.json`` and chunks, ``files``), and each must still exist
with that size, which catches truncated, emptied and lost chunk files.  (Zarr does not
write chunks that are all fill value, so the array metadata alone cannot say which chunk
files must exist.)  Markers written before sizes were recorded fall back to decoding the
first and last chunk of every array.  The full one (``verify=True``: every task before it
skips its node, ``fmapflow status --verify``) adds the digests.

While a run writes the store its driver holds ``STORE/.fmapflow.lock``
(:mod:`fmapflow.workflow.lock`); it is no Zarr node (Zarr skips it when it lists the root's
members, with a warning) and creating or overwriting a store keeps it.

A store is a local folder or an object-storage URL (``s3://bucket/run.zarr``, any fsspec
protocol; :class:`fmapflow.locations.Location`).  The rules above hold there too: an object
appears whole or not at all, the marker is written last, and its file sizes come from one
listing of the node.

Only numeric dtypes are stored; strings live in JSON attributes.  No pickles, no object
codecs.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from ..config import Config
from ..errors import InputError
from ..locations import Location, as_location
from ..log import get_logger
from .schema import FORMAT, FORMAT_VERSION, READABLE_VERSIONS, NodeSpec

__all__ = ["LOCK", "MARKER", "RunStore", "check_store_path", "digest", "open_task", "versions"]

MARKER = "_done"
LOCK = ".fmapflow.lock"  # the driver's lock file in the store folder (workflow.lock)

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


def check_store_path(path: str | os.PathLike | Location) -> None:
    """Refuse a store path that is a file or lies under one (an InputError naming it)."""
    loc = as_location(path)
    if loc.is_file():
        raise InputError(f"{loc}: is a file, not a store folder")
    if loc.local:  # object stores have no parent folders that could be files
        for parent in loc.path.parents:
            if parent.is_file():
                raise InputError(f"{loc}: {parent} is a file, not a folder")


def _entries(loc: Location) -> list[str]:
    """What a store folder holds besides the driver's lock file (names)."""
    return [n for n in loc.names() if n != LOCK]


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
    path : str, Path or Location
        Directory of the store: a local or shared file system path, or an fsspec URL
        (``s3://bucket/run.zarr``).
    mode : {"r", "r+"}
        Read-only (``status``, ``transfer``) or read-write (workers, the driver).
    storage_options : dict, optional
        fsspec options for a URL (see :mod:`fmapflow.locations`).

    Attributes
    ----------
    location : Location
        Where the store is.
    path : Path or str
        Its local path, or its URL.
    """

    def __init__(self, path: str | Path | Location, mode: str = "r", *,
                 storage_options: dict | None = None):
        self.location = as_location(path, storage_options)
        check_store_path(self.location)
        if not self.location.child("zarr.json").is_file():
            raise InputError(f"{self.path}: not a fmapflow store (no zarr.json)")
        try:
            self.root = zarr.open_group(self.location.zarr_store(read_only=mode == "r"),
                                        mode=mode)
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
        # why the last open_task found its node not finished though it had a marker
        self.redo_reason: str | None = None

    @property
    def path(self) -> Path | str:
        """The store's local path, or its URL."""
        return self.location.path if self.location.local else self.location.url

    # -- creation (driver) ---------------------------------------------------------------
    @classmethod
    def create(
        cls, path: str | Path | Location, *, config: Config, inputs: dict[str, Any],
        overwrite: bool = False, storage_options: dict | None = None,
    ) -> RunStore:
        """Create a new store, or open an existing one after checking it matches.

        Parameters
        ----------
        path : str, Path or Location
            A folder or an fsspec URL.
        config : Config
        inputs : dict
            ``{"ids": [...], "paths": [...]}`` of every discovered input shape.
        overwrite : bool
            Delete an existing store first.
        storage_options : dict, optional
            fsspec options for a URL.

        Raises
        ------
        InputError
            The existing store was made with another configuration or other inputs.
        """
        path = as_location(path, storage_options)
        check_store_path(path)
        is_store = path.child("zarr.json").is_file()
        if overwrite and path.exists():
            if is_store or not _entries(path):
                for name in _entries(path):  # everything but the lock of the run doing this
                    path.child(name).remove_tree()
                is_store = False
            else:
                raise InputError(f"{path}: exists and is not a fmapflow store; not deleting it")
        if is_store:
            st = cls(path, mode="r+")
            st.check_matches(config, inputs)
            return st
        if path.exists() and _entries(path):
            raise InputError(f"{path}: exists, is not empty and is not a fmapflow store")
        # "a", not "w": "w" would also delete the lock file (the folder holds nothing else)
        root = zarr.open_group(path.zarr_store(read_only=False), mode="a")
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
        new = json.loads(config.to_json())
        # a field added after the store was made counts as its default there
        defaults = json.loads(type(config)().to_json())
        old = {**{k: v for k, v in defaults.items() if k not in self.meta.get("config", {})},
               **self.meta.get("config", {})}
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

    @property
    def run_config(self) -> dict[str, Any]:
        """The run's configuration as resolved (``matcher``, ``levels``, refinement
        chosen), or as given while the run has not resolved it yet."""
        return dict(self.meta.get("resolved") or self.meta["config"])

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
        files = {name: self._array_files(path, name) for name in arrays}
        node.create_group(MARKER, attributes={"digests": digests, "files": files,
                                              **jsonable(attrs)}, overwrite=True)

    def _array_files(self, path: str, name: str) -> dict[str, int]:
        """Byte size of every file of an array (``zarr.json``, ``c/0/0``, ...)."""
        return self.location.child(*path.split("/"), name).file_sizes()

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
        """The marker of a finished node, or None if it is absent, incomplete or corrupt
        (logged; see :meth:`check`)."""
        m, problem = self.check(path, verify=verify)
        if problem is not None:
            log.warning("%s: %s; the task will be redone", path, problem)
        return m

    def check(self, path: str, *, verify: bool = True) -> tuple[dict[str, Any] | None,
                                                               str | None]:
        """``(marker, None)`` for a finished node; ``(None, None)`` when it has no marker
        (not done yet); ``(None, reason)`` when it has one but fails the check.

        Without ``verify`` only the cheap check (no array data read when the marker
        records file sizes; see the module docstring), with it also every digest.
        """
        try:
            m = dict(self.root[f"{path}/{MARKER}"].attrs)
        except (KeyError, FileNotFoundError):
            return None, None
        except Exception as exc:  # damaged marker metadata
            return None, f"unreadable completion marker ({type(exc).__name__}: {exc})"
        if not isinstance(m.get("digests"), dict):
            return None, "incomplete completion marker (no digests)"
        problem = self._files_problem(path, m)
        if problem is None and verify:
            problem = self._digest_problem(path, m["digests"])
        return (None, problem) if problem is not None else (m, None)

    def _files_problem(self, path: str, m: dict[str, Any]) -> str | None:
        files = m.get("files")
        if isinstance(files, dict):
            # one listing of the node (one request on an object store, not one per file)
            present = self.location.child(*path.split("/")).file_sizes()
            for name, sizes in files.items():
                for rel, size in sizes.items():
                    got = present.get(f"{name}/{rel}")
                    if got is None:
                        return f"{name}: file {rel} is missing"
                    if got < size:
                        return f"{name}: file {rel} truncated ({got} of {size} bytes)"
                    if got != size:
                        return f"{name}: file {rel} changed ({got} bytes, {size} when written)"
            return None
        for name in m["digests"]:  # a marker from before sizes were recorded
            try:
                _read_first_and_last_chunk(self.root[f"{path}/{name}"])
            except Exception as exc:  # truncated chunk, bad checksum, missing metadata
                return f"{name} unreadable ({type(exc).__name__}: {exc})"
        return None

    def _digest_problem(self, path: str, digests: dict[str, str]) -> str | None:
        for name, want in digests.items():
            try:
                got = digest(self.root[f"{path}/{name}"][...])
            except Exception as exc:  # truncated chunk, bad checksum, missing metadata
                return f"{name} unreadable ({type(exc).__name__}: {exc})"
            if got != want:
                return f"{name}: content does not match its digest"
        return None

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


def open_task(store_path: str | Location, node: str) -> tuple[RunStore, dict[str, Any] | None]:
    """A task's start: the store opened for writing, and the result the task returns at
    once (``status="skipped"``) when its node is already finished and verified."""
    store = RunStore(store_path, mode="r+")
    done, store.redo_reason = store.check(node)
    if done is None:
        if store.redo_reason is not None:
            log.warning("%s: %s; redoing it", node, store.redo_reason)
        return store, None
    return store, {"status": "skipped", "node": node, **done.get("summary", {})}


def _read_first_and_last_chunk(a) -> None:
    """Decode the first and the last chunk of a Zarr array (raises when one is damaged)."""
    if a.ndim == 0 or a.size == 0:
        a[...]
        return
    a[tuple(slice(0, min(c, s)) for c, s in zip(a.chunks, a.shape, strict=True))]
    a[tuple(slice((s - 1) // c * c, s) for c, s in zip(a.chunks, a.shape, strict=True))]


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
