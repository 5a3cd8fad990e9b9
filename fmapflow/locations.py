"""Where a store or an input file lives: a local path, or an fsspec URL (``s3://``, ``gs://``).

On Kubernetes and clouds a shared POSIX volume is rare, so ``--input`` and ``--store`` also
take object-storage URLs.  :class:`Location` is the one place that knows the difference:
local paths keep using :mod:`os` and :mod:`pathlib` (atomic ``O_EXCL`` creation, renames),
URLs go through `fsspec <https://filesystem-spec.readthedocs.io>`_ (``s3fs``, ``gcsfs``, ...
installed by the user: ``pip install fmapflow[s3]``).

Credentials and endpoints.  fsspec's own configuration applies (for S3 the usual
``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` / ``AWS_ENDPOINT_URL`` variables or
profiles, for GCS ``GOOGLE_APPLICATION_CREDENTIALS``); they are what Dask workers inherit and
are the recommended way.  ``storage_options`` (``fmapflow run --storage-options JSON``) are
passed to fsspec for every URL of a run; they travel with the tasks through the scheduler,
and are never written into a store.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import fsspec
from zarr.storage import FsspecStore

from .errors import InputError

__all__ = ["Location", "as_location", "is_url"]

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://")


def is_url(target: Any) -> bool:
    """Whether ``target`` is a URL with a scheme other than ``file://`` (a ``Path`` never is)."""
    if not isinstance(target, str):
        return False
    m = _SCHEME.match(target)
    return bool(m) and m.group(1).lower() != "file"


def _local_path(target: str | os.PathLike) -> Path:
    s = os.fspath(target)
    if isinstance(s, str) and s.lower().startswith("file://"):
        s = s[len("file://"):]
    return Path(s)


@dataclass(frozen=True)
class Location:
    """A local path or an fsspec URL, with the storage options used to reach it.

    Parameters
    ----------
    url : str
        An absolute local path, or a URL such as ``s3://bucket/runs/run.zarr``.
    storage_options : mapping, optional
        Keywords of the fsspec filesystem (``endpoint_url``, ``anon``, ...); left out of the
        ``repr`` since they may hold credentials.
    """

    url: str
    storage_options: Mapping[str, Any] = field(default_factory=dict, repr=False,
                                               compare=False)

    def __str__(self) -> str:
        return self.url

    def __fspath__(self) -> str:
        if not self.local:
            raise TypeError(f"{self.url}: an object-storage URL has no local path")
        return self.url

    # -- what it is ------------------------------------------------------------------------
    @property
    def local(self) -> bool:
        return not is_url(self.url)

    @property
    def path(self) -> Path:
        """The local path (TypeError for a URL)."""
        return Path(os.fspath(self))

    @property
    def protocol(self) -> str:
        return "file" if self.local else self.url.split("://", 1)[0].lower()

    def _fs(self):
        """``(filesystem, path inside it)`` of a URL (fsspec caches the filesystems)."""
        try:
            return fsspec.core.url_to_fs(self.url, **dict(self.storage_options))
        except ImportError as exc:  # s3fs / gcsfs missing
            raise self._no_backend(exc) from None
        except ValueError as exc:  # unknown protocol
            raise InputError(f"{self.url}: {exc}") from None

    def _no_backend(self, exc: ImportError) -> InputError:
        return InputError(
            f"{self.url}: reading {self.protocol}:// URLs needs an fsspec back-end that is not "
            f"installed ({exc}); e.g. `pip install fmapflow[s3]` for s3://")

    def _fresh(self):
        """:meth:`_fs` with fsspec's listing cache dropped for this path: other processes
        (the workers, another driver) write the same store."""
        fs, p = self._fs()
        fs.invalidate_cache(p)
        return fs, p

    @property
    def name(self) -> str:
        return PurePosixPath(self.url.split("://", 1)[-1]).name if not self.local \
            else self.path.name

    @property
    def suffix(self) -> str:
        return PurePosixPath(self.name).suffix

    def child(self, *parts: str) -> Location:
        """The location ``self/part/...`` (same storage options)."""
        if self.local:
            return Location(str(self.path.joinpath(*parts)), self.storage_options)
        return Location("/".join([self.url.rstrip("/"), *[p.strip("/") for p in parts]]),
                        self.storage_options)

    @property
    def parent(self) -> Location:
        if self.local:
            return Location(str(self.path.parent), self.storage_options)
        scheme, rest = self.url.split("://", 1)
        return Location(f"{scheme}://{str(PurePosixPath(rest.rstrip('/')).parent)}",
                        self.storage_options)

    # -- queries ---------------------------------------------------------------------------
    def exists(self) -> bool:
        if self.local:
            return self.path.exists()
        fs, p = self._fresh()
        return bool(fs.exists(p))

    def is_file(self) -> bool:
        if self.local:
            return self.path.is_file()
        fs, p = self._fresh()
        return bool(fs.isfile(p))

    def is_dir(self) -> bool:
        if self.local:
            return self.path.is_dir()
        fs, p = self._fresh()
        return bool(fs.isdir(p))

    def names(self) -> list[str]:
        """Names of the entries directly inside (a missing folder has none)."""
        if self.local:
            return sorted(p.name for p in self.path.iterdir()) if self.path.is_dir() else []
        fs, p = self._fresh()
        try:
            entries = fs.ls(p, detail=False)
        except FileNotFoundError:
            return []
        base = p.rstrip("/")
        return sorted({PurePosixPath(e).name for e in entries if e.rstrip("/") != base})

    def file_sizes(self) -> dict[str, int]:
        """Byte size of every file under this folder, by POSIX path relative to it."""
        if self.local:
            root = self.path
            if not root.is_dir():
                return {}
            return {f.relative_to(root).as_posix(): f.stat().st_size
                    for f in sorted(root.rglob("*")) if f.is_file()}
        fs, p = self._fresh()
        try:
            found = fs.find(p, detail=True)
        except FileNotFoundError:
            return {}
        base = p.rstrip("/") + "/"
        return {k[len(base):]: int(v.get("size") or 0) for k, v in sorted(found.items())
                if k.startswith(base) and v.get("type", "file") == "file"}

    def find(self, suffixes: tuple[str, ...]) -> list[Location]:
        """Every file under this folder whose name ends with one of ``suffixes`` (any case)."""
        fs, p = self._fresh()
        scheme = self.protocol
        out = []
        for k in sorted(fs.find(p)):
            if k.lower().endswith(suffixes):
                out.append(Location(f"{scheme}://{k}", self.storage_options))
        return out

    # -- bytes -----------------------------------------------------------------------------
    def read_bytes(self) -> bytes | None:
        """The file's bytes, None if it does not exist."""
        try:
            if self.local:
                return self.path.read_bytes()
            fs, p = self._fresh()
            return fs.cat_file(p)
        except FileNotFoundError:
            return None

    def write_bytes(self, data: bytes) -> None:
        """Write (replace) the file; it appears whole (local: beside, then renamed; object
        stores: one PUT)."""
        if self.local:
            tmp = self.path.with_name(self.path.name + f".{os.getpid()}.part")
            tmp.write_bytes(data)
            os.replace(tmp, self.path)
            return
        fs, p = self._fs()
        fs.pipe_file(p, data)

    def create(self, data: bytes) -> None:
        """Create the file with ``data`` only if it does not exist (FileExistsError if it
        does): ``O_EXCL`` locally, a conditional write (``If-None-Match``) on object stores
        that support one (S3, GCS)."""
        if self.local:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            return
        fs, p = self._fs()
        fs.pipe_file(p, data, mode="create")

    def remove(self) -> None:
        """Delete the file (no error if it is gone)."""
        if self.local:
            self.path.unlink(missing_ok=True)
            return
        fs, p = self._fs()
        with contextlib.suppress(FileNotFoundError):
            fs.rm_file(p)

    def remove_tree(self) -> None:
        """Delete a folder and everything under it (a file or link: just it)."""
        if self.local:
            p = self.path
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
            return
        fs, p = self._fs()
        with contextlib.suppress(FileNotFoundError):
            fs.rm(p, recursive=True)

    # -- zarr ------------------------------------------------------------------------------
    def zarr_store(self, *, read_only: bool):
        """What :func:`zarr.open_group` opens: the path, or an fsspec-backed store."""
        if self.local:
            return str(self.path)
        try:
            return FsspecStore.from_url(self.url, storage_options=dict(self.storage_options),
                                        read_only=read_only)
        except ImportError as exc:
            raise self._no_backend(exc) from None


def as_location(target: str | os.PathLike | Location, storage_options: Mapping | None = None,
                ) -> Location:
    """A :class:`Location` for a path, a URL or a Location (``storage_options`` replace
    those of a given Location when given)."""
    if isinstance(target, Location):
        if storage_options is None:
            return target
        return Location(target.url, dict(storage_options))
    opts = dict(storage_options or {})
    if is_url(target):
        return Location(str(target).rstrip("/"), opts)
    return Location(str(_local_path(target)), opts)
