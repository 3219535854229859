"""Where the per-run tasks run: in this process (:class:`LocalExecutor`, today's path) or as Ray
tasks on a cluster (:class:`RayExecutor`).

A task is a module-level function of :mod:`slamsteer.fleet.tasks` called with small arguments
(paths, config dicts) that writes its run's part of the output itself and returns a small dict;
nothing large travels through the driver. Each task is guarded: an exception of the task's own
(bad data: a UserError, any error of the run) becomes a failed :class:`Outcome` that names the
run, and the other runs go on. A task whose worker process dies (killed, out of memory,
``os._exit``) is retried by Ray up to ``max_retries`` times; only then is it a failed outcome.
"""

from __future__ import annotations

import logging
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from slamsteer.errors import UserError

#: How often Ray reruns a task whose worker died (an exception of the task is never retried).
MAX_RETRIES = 3
#: Seconds to wait for a TCP connection to a ``host:port`` Ray address before refusing it.
CONNECT_TIMEOUT_S = 3.0


@dataclass
class Outcome:
    """What one task gave: ``ok`` with the task's ``value`` (a small dict), or not ``ok`` with
    ``error`` (one line: the run's own failure, or the worker dying ``max_retries`` + 1 times)."""

    name: str
    ok: bool
    value: Any = None
    error: str = ""


def guarded(fn: Callable[..., Any], *args: Any) -> tuple[bool, Any]:
    """Run ``fn(*args)``; ``(True, value)``, or ``(False, "one line")`` when it raised. Runs
    inside the worker, so that a run's own failure is a result, not a retried task."""
    try:
        return True, fn(*args)
    except Exception as exc:  # a run's failure is reported, never raised into the others
        text = str(exc).strip().splitlines()
        return False, f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


class LocalExecutor:
    """Runs the tasks one after the other in this process (the path without ``--ray``)."""

    workers = 1
    description = "local (this process)"

    def map(
        self, fn: Callable[..., Any], calls: Sequence[tuple], names: Sequence[str]
    ) -> list[Outcome]:
        """``fn(*args)`` for every ``args`` of ``calls``, in order; one :class:`Outcome` each."""
        out = []
        for name, args in zip(names, calls):
            ok, value = guarded(fn, *args)
            out.append(Outcome(name, ok, value if ok else None, "" if ok else value))
        return out

    def close(self) -> None:
        pass

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_reachable(address: str) -> None:
    """UserError unless ``host:port`` accepts a TCP connection (Ray's own connect retries for
    about a minute before it fails)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise UserError(
            f"--ray {address!r}: not an address (give HOST:PORT, ray://HOST:PORT, auto or "
            "local[:CPUS])"
        )
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise UserError(f"--ray {address}: Ray cluster unreachable ({exc})") from None


class RayExecutor:
    """Runs each task as a Ray task (``num_cpus=1``, retried ``max_retries`` times when its
    worker dies). ``address``: ``auto`` (the cluster this machine belongs to, as ``ray start``
    made it), ``HOST:PORT`` or ``ray://HOST:PORT`` (a cluster's head), ``local`` or
    ``local:CPUS`` (start a cluster of CPUS workers on this machine, for one machine or tests).
    An unreachable address is a UserError raised here, before anything is written."""

    def __init__(self, address: str, max_retries: int = MAX_RETRIES) -> None:
        import ray

        self.address = address
        self.max_retries = max_retries
        self._owns = False
        kwargs: dict[str, Any] = {
            "log_to_driver": False,
            "include_dashboard": False,
            "logging_level": logging.WARNING,
        }
        if ray.is_initialized():
            pass  # e.g. a test that started a local cluster itself
        elif address == "local" or address.startswith("local:"):
            cpus = address.partition(":")[2]
            if cpus and not cpus.isdigit():
                raise UserError(f"--ray {address!r}: local:CPUS needs a whole number")
            # address "local": a new cluster even when RAY_ADDRESS or another one is around
            ray.init(address="local", num_cpus=int(cpus) if cpus else None, **kwargs)
            self._owns = True
        else:
            if address != "auto" and not address.startswith("ray://"):
                _check_reachable(address)
            try:
                ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                line = str(exc).strip().splitlines()
                raise UserError(
                    f"--ray {address}: Ray cluster unreachable ({line[0] if line else exc})"
                ) from None
            self._owns = True
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.description = f"ray {address} ({self.workers} CPUs)"
        self._remote = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(
            guarded
        )

    def map(
        self, fn: Callable[..., Any], calls: Sequence[tuple], names: Sequence[str]
    ) -> list[Outcome]:
        """Submit ``fn(*args)`` for every ``args`` of ``calls`` as Ray tasks and wait for all;
        one :class:`Outcome` each, in the order of ``calls``."""
        import ray
        from ray.exceptions import RayError

        refs = [self._remote.remote(fn, *args) for args in calls]
        index = {ref: i for i, ref in enumerate(refs)}
        out: list[Outcome | None] = [None] * len(refs)
        pending = list(refs)
        t0 = time.perf_counter()
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                try:
                    ok, value = ray.get(ref)
                    out[i] = Outcome(names[i], ok, value if ok else None, "" if ok else value)
                except RayError as exc:  # the worker died on every try
                    line = str(exc).strip().splitlines()
                    out[i] = Outcome(
                        names[i],
                        False,
                        error=f"its worker died on all {self.max_retries + 1} tries "
                        f"({type(exc).__name__}{': ' + line[0] if line else ''})",
                    )
            if sys.stderr.isatty():
                n = len(refs) - len(pending)
                print(
                    f"\r{n}/{len(refs)} tasks done ({time.perf_counter() - t0:.0f} s)",
                    end="" if pending else "\n",
                    file=sys.stderr,
                )
        return [o for o in out if o is not None]

    def close(self) -> None:
        """Disconnect from (or stop) the cluster this executor connected to (or started)."""
        if self._owns:
            import ray

            ray.shutdown()
            self._owns = False

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_executor(address: str | None) -> LocalExecutor | RayExecutor:
    """The executor of a ``--ray`` option: local when None, else :class:`RayExecutor`."""
    return LocalExecutor() if address is None else RayExecutor(address)
