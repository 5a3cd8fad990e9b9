"""The driver's lock on a run store: one ``fmapflow run`` writes a store at a time.

Two drivers on one store would both submit every unfinished task and compute the same
groups twice (each task only skips nodes that are already *finished*).  So the driver
takes ``STORE/.fmapflow.lock`` before it creates or opens the store for writing and removes
it when the run ends, also on an error or Ctrl-C.  The file is created atomically
(``O_CREAT | O_EXCL``) and holds JSON: ``host``, ``pid``, ``started`` (UTC) and
``command``.  A second driver finds it and stops with an InputError naming the holder, or
with ``wait`` polls every :data:`POLL_SECONDS` until it is released.

While it holds the lock the driver rewrites its ``heartbeat`` (UTC) every
:data:`HEARTBEAT_SECONDS`.  A lock is *stale* when

- its host is this host and its pid is no longer running (``os.kill(pid, 0)`` raises
  ProcessLookupError, e.g. after ``kill -9`` or a power cut), or
- its heartbeat is older than its ``stale_after`` seconds (:data:`STALE_SECONDS` by
  default), whatever the host: the run of another host, or of a container restarted with
  the same pid, that died without removing its lock.

A driver that finds a stale lock logs a warning and takes it over.  A lock written before
heartbeats existed, of another host, counts as held until its run removes it or a user
deletes the file.  Only drivers take the lock: Dask workers write inside their own task
nodes, and readers (``status``, ``transfer``, the apps) never take it.

On an object store (``s3://...``) the lock is an object created with a conditional write
(``If-None-Match: *``, fsspec's ``mode="create"``), so of two drivers starting at once one
gets it.  Taking over a stale lock there reads, compares and deletes it: two drivers that
find the same stale lock within milliseconds could both proceed, which each one's heartbeat
then reports (the results stay correct: tasks skip finished nodes and markers are verified).
"""

from __future__ import annotations

import calendar
import contextlib
import json
import os
import shlex
import socket
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..locations import Location, as_location
from ..log import get_logger
from .store import LOCK, check_store_path

__all__ = ["HEARTBEAT_SECONDS", "LOCK", "POLL_SECONDS", "STALE_SECONDS", "lock_holder",
           "store_lock"]

POLL_SECONDS = 5.0  # how often a waiting driver looks at the lock again
HEARTBEAT_SECONDS = 60.0  # how often the holder rewrites its heartbeat
STALE_SECONDS = 600.0  # a lock whose heartbeat is this old is stale (any host)

log = get_logger("fmapflow.workflow.lock")


def lock_holder(store: str | Path | Location) -> dict[str, Any] | None:
    """What the lock file of a store says (``{}`` if unreadable), or None without one;
    ``stale`` is True when its run is known to be gone (this host and pid not running, or
    no heartbeat for its ``stale_after`` seconds)."""
    raw = _read(as_location(store).child(LOCK))
    if raw is None:
        return None
    holder = _parse(raw)
    return {**holder, "stale": _is_dead(holder)} if holder else holder


@contextlib.contextmanager
def store_lock(store: str | Path | Location, *, wait: bool = False,
               command: str | None = None, poll: float | None = None,
               storage_options: dict | None = None) -> Iterator[Path | str]:
    """Hold the lock of a store (a local folder is created if needed) for the ``with`` block.

    Parameters
    ----------
    store : str, Path or Location
        The store folder, or its URL.
    wait : bool
        When another run holds the store, wait until it is released instead of raising.
    command : str, optional
        Recorded in the lock file (default: this process's command line).
    poll : float, optional
        Seconds between two looks while waiting (default :data:`POLL_SECONDS`).
    storage_options : dict, optional
        fsspec options for a URL.

    Yields
    ------
    Path or str
        The lock file (its URL on an object store).

    Raises
    ------
    InputError
        The store path is a file; or another live run holds the store (without ``wait``):
        the message names its pid, host, start time and command.
    """
    where = as_location(store, storage_options)
    check_store_path(where)
    created = False
    if where.local:
        path = where.path
        created = not path.exists()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{path}: cannot create the store folder: {exc}") from exc
    lock = where.child(LOCK)
    info = _acquire(lock, wait=wait, command=command, poll=poll)
    beat = _Heartbeat(lock, info)
    try:
        yield lock.path if lock.local else lock.url
    finally:
        beat.stop()
        _release(lock, info["token"])
        if created:
            with contextlib.suppress(OSError):  # a run that wrote nothing leaves nothing
                where.path.rmdir()


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _encode(info: dict[str, Any]) -> bytes:
    return (json.dumps(info, indent=2) + "\n").encode()


def _folder(lock: Location) -> str:
    return str(lock.parent)


def _acquire(lock: Location, *, wait: bool, command: str | None,
             poll: float | None) -> dict[str, Any]:
    now = _now()
    info = {"host": socket.gethostname(), "pid": os.getpid(), "started": now,
            "command": command or _command(), "token": uuid.uuid4().hex,
            "heartbeat": now, "stale_after": STALE_SECONDS}
    mine = _encode(info)
    waiting_since = None
    while True:
        try:
            lock.create(mine)
        except FileExistsError:
            pass
        except (OSError, InputError) as exc:  # no bucket, no permission, no back-end
            raise InputError(f"{lock}: cannot create the lock file: {exc}") from exc
        else:
            if _read(lock) == mine:  # also catches a back-end that ignored mode="create"
                if waiting_since is not None:
                    log.info("%s: lock released after %.0f s; starting", _folder(lock),
                             time.monotonic() - waiting_since)
                return info
        raw = _read(lock)
        if raw == b"":  # its creator has not written it yet
            time.sleep(0.2)
            raw = _read(lock)
        if raw is None:  # released in the meantime
            continue
        holder = _parse(raw)
        if _is_dead(holder):
            log.warning("%s: taking over the lock of a run that is no longer running (%s)",
                        _folder(lock), _who(holder))
            _remove_if_unchanged(lock, raw)
            continue
        held = f"{_folder(lock)}: {_who(holder)}"
        if not wait:
            raise InputError(
                f"{held}; wait for it (`fmapflow run --wait`), or remove {lock} if that run "
                "is dead")
        if waiting_since is None:
            waiting_since = time.monotonic()
            log.info("%s; waiting for it to finish (checking every %.0f s)", held,
                     poll or POLL_SECONDS)
        time.sleep(poll or POLL_SECONDS)


class _Heartbeat:
    """Rewrites the holder's ``heartbeat`` every :data:`HEARTBEAT_SECONDS` (a daemon
    thread), so that other hosts can tell a live run from a dead one; stops, with an
    error logged, when the lock is no longer this run's."""

    def __init__(self, lock: Location, info: dict[str, Any]):
        self.lock, self.info = lock, dict(info)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True,
                                        name="fmapflow-lock-heartbeat")
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_SECONDS):
            try:
                if _parse(_read(self.lock) or b"").get("token") != self.info["token"]:
                    log.error("%s: the lock of this run was removed or taken over by another "
                              "run while it ran; two runs may now write this store",
                              _folder(self.lock))
                    return
                self.info["heartbeat"] = _now()
                self.lock.write_bytes(_encode(self.info))
            except Exception as exc:  # a transient storage error: try again next beat
                log.warning("%s: could not renew the lock's heartbeat (%s)",
                            _folder(self.lock), exc)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)


def _release(lock: Location, token: str) -> None:
    raw = _read(lock)
    if raw is not None and _parse(raw).get("token") == token:
        lock.remove()
    else:
        log.warning("%s: the lock of this run was removed or replaced while it ran",
                    _folder(lock))


def _command() -> str:
    return shlex.join(sys.argv)[:500] or "python"


def _read(lock: Location) -> bytes | None:
    try:
        return lock.read_bytes()
    except FileNotFoundError:
        return None
    except OSError:
        return b"?"


def _parse(raw: bytes) -> dict[str, Any]:
    try:
        holder = json.loads(raw)
    except ValueError:
        return {}
    return holder if isinstance(holder, dict) else {}


def _who(holder: dict[str, Any]) -> str:
    if not holder:
        return "held by an unknown run (the lock file is not readable)"
    text = (f"held by pid {holder.get('pid', '?')} on host {holder.get('host', '?')} since "
            f"{holder.get('started', '?')} ({holder.get('command', '?')})")
    age = _heartbeat_age(holder)
    if age is not None:
        text += (f"; last heartbeat {age:.0f} s ago (stale after "
                 f"{_stale_after(holder):.0f} s without one)")
    elif holder.get("host") != socket.gethostname():
        text += " (another host: whether it still runs cannot be checked from here)"
    return text


def _stale_after(holder: dict[str, Any]) -> float:
    value = holder.get("stale_after")
    return float(value) if isinstance(value, (int, float)) and value > 0 else STALE_SECONDS


def _heartbeat_age(holder: dict[str, Any]) -> float | None:
    """Seconds since the holder's last heartbeat (None: no readable heartbeat)."""
    beat = holder.get("heartbeat")
    if not isinstance(beat, str):
        return None
    try:
        t = calendar.timegm(time.strptime(beat, "%Y-%m-%dT%H:%M:%SZ"))
    except ValueError:
        return None
    return max(0.0, time.time() - t)


def _is_dead(holder: dict[str, Any]) -> bool:
    """Whether the holder is known to be gone: no heartbeat for ``stale_after`` seconds,
    or a process of this host that no longer exists."""
    age = _heartbeat_age(holder)
    if age is not None and age > _stale_after(holder):
        return True
    pid = holder.get("pid")
    if holder.get("host") != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return False
    if pid == os.getpid():
        return False  # another thread of this process holds it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # PermissionError: it runs, as another user
        return False
    return False


def _remove_if_unchanged(lock: Location, raw: bytes) -> None:
    """Remove a stale lock unless another run has replaced it since it was read."""
    if not lock.local:  # no atomic rename on object stores: compare, then delete
        if _read(lock) == raw:
            lock.remove()
        return
    _remove_local_if_unchanged(lock.path, raw)


def _remove_local_if_unchanged(lock: Path, raw: bytes) -> None:
    aside = lock.with_name(f"{LOCK}.{socket.gethostname()}.{os.getpid()}.stale")
    try:
        os.rename(lock, aside)  # atomic: of two runs taking over, one gets the file
    except FileNotFoundError:
        return
    try:
        if aside.read_bytes() != raw:  # a fresh lock taken meanwhile: give it back
            with contextlib.suppress(OSError):
                os.link(aside, lock)
    finally:
        aside.unlink(missing_ok=True)
