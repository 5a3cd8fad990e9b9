"""The driver's lock on a run store: one ``fmapflow run`` writes a store at a time.

Two drivers on one store would both submit every unfinished task and compute the same
groups twice (each task only skips nodes that are already *finished*).  So the driver
takes ``STORE/.fmapflow.lock`` before it creates or opens the store for writing and removes
it when the run ends, also on an error or Ctrl-C.  The file is created atomically
(``O_CREAT | O_EXCL``) and holds JSON: ``host``, ``pid``, ``started`` (UTC) and
``command``.  A second driver finds it and stops with an InputError naming the holder, or
with ``wait`` polls every :data:`POLL_SECONDS` until it is released.

A lock is *stale* when its host is this host and its pid is no longer running
(``os.kill(pid, 0)`` raises ProcessLookupError, e.g. after ``kill -9`` or a power cut): the
driver logs a warning and takes the lock over.  The pid of a lock taken on another host
cannot be checked from here, so such a lock counts as held until its run removes it or a
user deletes the file.  Only drivers take the lock: Dask workers write inside their own
task nodes, and readers (``status``, ``transfer``, the apps) never take it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..log import get_logger
from .store import LOCK, check_store_path

__all__ = ["LOCK", "POLL_SECONDS", "lock_holder", "store_lock"]

POLL_SECONDS = 5.0  # how often a waiting driver looks at the lock again

log = get_logger("fmapflow.workflow.lock")


def lock_holder(store: str | Path) -> dict[str, Any] | None:
    """What the lock file of a store says (``{}`` if unreadable), or None without one;
    ``stale`` is True when its run is known to be gone (this host, pid not running)."""
    raw = _read(Path(store) / LOCK)
    if raw is None:
        return None
    holder = _parse(raw)
    return {**holder, "stale": _is_dead(holder)} if holder else holder


@contextlib.contextmanager
def store_lock(store: str | Path, *, wait: bool = False, command: str | None = None,
               poll: float | None = None) -> Iterator[Path]:
    """Hold the lock of a store (its folder is created if needed) for the ``with`` block.

    Parameters
    ----------
    store : str or Path
        The store folder.
    wait : bool
        When another run holds the store, wait until it is released instead of raising.
    command : str, optional
        Recorded in the lock file (default: this process's command line).
    poll : float, optional
        Seconds between two looks while waiting (default :data:`POLL_SECONDS`).

    Raises
    ------
    InputError
        The store path is a file; or another live run holds the store (without ``wait``):
        the message names its pid, host, start time and command.
    """
    path = Path(store)
    check_store_path(path)
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cannot create the store folder: {exc}") from exc
    lock = path / LOCK
    mine = _acquire(lock, wait=wait, command=command, poll=poll)
    try:
        yield lock
    finally:
        _release(lock, mine)
        if created:
            with contextlib.suppress(OSError):  # a run that wrote nothing leaves nothing
                path.rmdir()


def _acquire(lock: Path, *, wait: bool, command: str | None, poll: float | None) -> bytes:
    info = {"host": socket.gethostname(), "pid": os.getpid(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "command": command or _command()}
    mine = (json.dumps(info, indent=2) + "\n").encode()
    waiting_since = None
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pass
        except OSError as exc:
            raise InputError(f"{lock}: cannot create the lock file: {exc}") from exc
        else:
            with os.fdopen(fd, "wb") as f:
                f.write(mine)
            if waiting_since is not None:
                log.info("%s: lock released after %.0f s; starting", lock.parent,
                         time.monotonic() - waiting_since)
            return mine
        raw = _read(lock)
        if raw == b"":  # its creator has not written it yet
            time.sleep(0.2)
            raw = _read(lock)
        if raw is None:  # released in the meantime
            continue
        holder = _parse(raw)
        if _is_dead(holder):
            log.warning("%s: taking over the lock of a run that is no longer running (%s)",
                        lock.parent, _who(holder))
            _remove_if_unchanged(lock, raw)
            continue
        held = f"{lock.parent}: {_who(holder)}"
        if not wait:
            raise InputError(
                f"{held}; wait for it (`fmapflow run --wait`), or remove {lock} if that run "
                "is dead")
        if waiting_since is None:
            waiting_since = time.monotonic()
            log.info("%s; waiting for it to finish (checking every %.0f s)", held,
                     poll or POLL_SECONDS)
        time.sleep(poll or POLL_SECONDS)


def _release(lock: Path, mine: bytes) -> None:
    raw = _read(lock)
    if raw == mine:
        lock.unlink(missing_ok=True)
    else:
        log.warning("%s: the lock of this run was removed or replaced while it ran",
                    lock.parent)


def _command() -> str:
    return shlex.join(sys.argv)[:500] or "python"


def _read(lock: Path) -> bytes | None:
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
    if holder.get("host") != socket.gethostname():
        text += " (another host: whether it still runs cannot be checked from here)"
    return text


def _is_dead(holder: dict[str, Any]) -> bool:
    """Whether the holder is a process of this host that no longer exists."""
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


def _remove_if_unchanged(lock: Path, raw: bytes) -> None:
    """Remove a stale lock unless another run has replaced it since it was read."""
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
