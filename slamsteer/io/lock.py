"""A lock file in a run folder while a task writes it, so that no other task reads (or writes)
a half-written run.

``<run>/.slamsteer-writing.lock`` holds ``{"host", "pid", "what", "since"}`` and is created
with ``O_CREAT | O_EXCL`` (atomic on a local or NFS v3+ file system). A lock left by a process
that died on this host is stale and taken over; one from another host is respected until
removed by hand (its owner cannot be checked from here).
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from slamsteer.errors import UserError

LOCK_NAME = ".slamsteer-writing.lock"


def _holder(lock: Path) -> dict | None:
    """The live holder of ``lock`` (its JSON), or None when absent or stale (dead on this host)."""
    try:
        info = json.loads(lock.read_text() or "{}")
    except FileNotFoundError:
        return None
    except (OSError, json.JSONDecodeError):
        info = {}  # being written this instant, or garbage: treat as held
    if info.get("host") == socket.gethostname() and isinstance(info.get("pid"), int):
        try:
            os.kill(info["pid"], 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
    return info


def _refusal(run_dir: Path, info: dict) -> UserError:
    return UserError(
        f"{run_dir}: being written by another task ({info.get('what', '?')}, host "
        f"{info.get('host', '?')} pid {info.get('pid', '?')}); lock file {run_dir / LOCK_NAME}"
    )


def refuse_if_locked(run_dir: str | os.PathLike) -> None:
    """UserError when another live task holds ``run_dir``'s lock (it is being written)."""
    run_dir = Path(run_dir)
    info = _holder(run_dir / LOCK_NAME)
    if info is not None and info.get("pid") != os.getpid():
        raise _refusal(run_dir, info)


@contextmanager
def run_lock(run_dir: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold ``run_dir``'s lock while writing it (the folder is created); UserError when another
    live task holds it. A stale lock (its process died on this host) is taken over."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / LOCK_NAME
    info = {"host": socket.gethostname(), "pid": os.getpid(), "what": what, "since": time.time()}
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _holder(lock)
            if holder is not None:
                raise _refusal(run_dir, holder) from None
            lock.unlink(missing_ok=True)  # stale: its writer died
            continue
        with os.fdopen(fd, "w") as handle:
            json.dump(info, handle)
        break
    else:
        raise _refusal(run_dir, _holder(lock) or {})
    try:
        yield lock
    finally:
        lock.unlink(missing_ok=True)
