"""The Zarr store of a run: layout, completion markers, verification, read access.

Layout (Zarr v3 directory store; ``N`` shapes, ``K`` basis size, ``m`` samples)::

    STORE.zarr/
      zarr.json                 root attrs "fmapflow": format, config, versions, inputs
                                (ids and paths), failures, the hierarchy (groups per level)
      shapes/d2                 (N, 64) float64 D2 descriptors            [driver]
      shapes/n_vertices         (N,) int64                                 [driver]
      levels/1/<g>/             one level-1 group (shapes)                 [task solve-1-g]
          members               (n,) int64 shape indices
          samples               (n, m) int64 farthest-point samples
          evals                 (n, K) float64 Laplacian eigenvalues
          evecs                 (sum n_vertices, K) float32 basis at the vertices
          offsets               (n + 1,) int64 row offsets of each member in evecs
          Y, Y_pinv             (n, L_g, K), (n, K, L_g) latent maps Y_{i,g}, Y_{i,g}^+
          vertex_ids            (sum n_vertices,) int64 file vertex id of every evecs row
          reps, rep_vertices, rep_faces, rep_offsets
                                representatives (positions) sampled by (12), their meshes
          rep_rigid_*           their rigid matching data (rigid matcher only; see
                                fmapflow.maps.rigid.rigid_shapes_to_arrays)
          _done/                completion marker (attrs: digests, stats)
      levels/<l>/<G>/           an upper-level group (latent spaces of level l-1)
          init/<k>/             maps (12) of edges {k, l}, l > k, both ways [task init-l-G-k]
              edges             (e, 2) int64 member positions (k, l)
              X                 (e, Lmax, Lmax) float64, padded
              _done/
          members, Y, Y_pinv    (n, L_G, Lmax), (n, Lmax, L_G): Ybar_{k,G}   [task solve-l-G]
          _done/
      network/<b>/              composed maps (10) of a batch of shapes    [task compose-b]
          members, Y, Y_pinv    (n, L, K), (n, K, L) in the unified latent space
          _done/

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
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from ..config import Config
from ..errors import InputError
from ..log import get_logger

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RunStore",
    "digest",
    "versions",
]

FORMAT = "fmapflow-run-store"
FORMAT_VERSION = 1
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
    import cvxpy
    import dask
    import distributed
    import scipy
    import trimesh

    from .. import __version__

    return {
        "fmapflow": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "zarr": zarr.__version__,
        "dask": dask.__version__,
        "distributed": distributed.__version__,
        "trimesh": trimesh.__version__,
        "cvxpy": cvxpy.__version__,
    }


def level_path(level: int, group: int) -> str:
    return f"levels/{level}/{group}"


def init_path(level: int, group: int, member: int) -> str:
    return f"levels/{level}/{group}/init/{member}"


def network_path(batch: int) -> str:
    return f"network/{batch}"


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
        if meta.get("format_version") != FORMAT_VERSION:
            raise InputError(
                f"{self.path}: store format version {meta.get('format_version')} is not "
                f"supported (this fmapflow writes version {FORMAT_VERSION})"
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
    def write_node(self, path: str, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
        """Write a task's arrays, then its completion marker (last)."""
        node = self.root.require_group(path)
        if MARKER in node:
            del node[MARKER]
        digests = {}
        for name, a in arrays.items():
            a = np.asarray(a)
            if a.dtype.kind not in "biuf":
                raise TypeError(f"{path}/{name}: only numeric arrays are stored ({a.dtype})")
            chunks = _chunks(a)
            node.create_array(
                name, shape=a.shape, dtype=a.dtype, chunks=chunks,
                compressors=_compressors(), overwrite=True, fill_value=0,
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
    def write_driver_array(self, path: str, a: np.ndarray) -> None:
        a = np.asarray(a)
        self.root.create_array(path, shape=a.shape, dtype=a.dtype, chunks=_chunks(a),
                               compressors=_compressors(), overwrite=True, fill_value=0)[...] = a

    def has(self, path: str) -> bool:
        return path in self.root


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
