"""Executors: where the harness runs its jobs (cells or shards of cells).

``LocalExecutor`` runs them one after another in this process. ``RayExecutor`` (the
``ray`` extra) runs them on a Ray cluster, started locally or joined at an address.
Both yield (item, result) pairs; results never depend on the executor.
"""

from __future__ import annotations

import ipaddress
import os
import sys
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal, Protocol, TypeVar

import torch

T = TypeVar("T")

# Without this variable (read when ray is first imported) Ray swaps a loopback node address
# for the machine's outward one, and its servers then listen on every interface.
_RAY_CLUSTER_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LOOPBACK = "127.0.0.1"


class Executor(Protocol):
    def map(
        self, fn: Callable[[Any], Any], items: Sequence[T], keys: Sequence[str] | None = None
    ) -> Iterator[tuple[T, Any]]:
        """Yield ``(item, fn(item.spec if it has one else item))`` for every item, in any
        order (as they finish)."""
        ...


def _arg(item: Any) -> Any:
    return getattr(item, "spec", item)


class LocalExecutor:
    """Runs every job in this process, in order."""

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[T], keys: Sequence[str] | None = None
    ) -> Iterator[tuple[T, Any]]:
        for item in items:
            yield item, fn(_arg(item))


def _is_loopback(address: str | None) -> bool:
    """Whether a Ray address ("HOST:PORT"; None: a new local cluster) is on this machine's
    loopback interface."""
    if address is None:
        return True
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _valid_address(address: str) -> bool:
    host, sep, port = address.rpartition(":")
    return bool(sep and host.strip("[]") and port.isdigit() and 1 <= int(port) <= 65535)


def _reachable(address: str, timeout_s: float) -> bool:
    """Whether something accepts a TCP connection at ``address`` ("HOST:PORT") within
    ``timeout_s`` (Ray's own join waits without end when nothing listens)."""
    import socket

    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


# Seconds to wait for a Ray cluster at --address to answer before giving up.
CONNECT_TIMEOUT_S = 10.0


def _import_ray(loopback: bool) -> Any:
    """Import Ray; for a loopback cluster, first set the variables that keep it on loopback
    and without usage reports (no network)."""
    if loopback:
        if sys.modules.get("ray") is not None and _RAY_CLUSTER_VAR not in os.environ:
            raise RuntimeError(
                f"ray was imported before RayExecutor could set {_RAY_CLUSTER_VAR}=0, without "
                f"which Ray listens beyond loopback: set it before importing ray"
            )
        os.environ.setdefault(_RAY_CLUSTER_VAR, "0")
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ImportError("RayExecutor needs Ray: pip install 'ldmg[ray]'") from None
    return ray


def _call(fn: Callable[[Any], Any], arg: Any, threads: int) -> Any:
    """What a Ray task runs: ``fn(arg)`` with ``threads`` torch threads."""
    torch.set_num_threads(threads)
    return fn(arg)


class RayExecutor:
    """Runs every job as a Ray task (one CPU each), at most ``workers`` at a time.

    address: None starts a local cluster of ``workers`` CPUs whose processes listen on
    127.0.0.1 only (no dashboard, no usage stats); "HOST:PORT" joins a running cluster
    (``ray start --head ...``). A loopback address, or none, sets the environment variables
    that keep Ray on loopback, which only works before ``ray`` is first imported (checked
    before and after it starts). threads_per_worker: torch threads inside each task. Use it
    as a context manager, or call :meth:`close`, to shut the cluster down (or disconnect
    from a joined one).
    """

    def __init__(self, workers: int, address: str | None = None, threads_per_worker: int = 1):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if threads_per_worker < 1:
            raise ValueError(f"threads_per_worker must be >= 1, got {threads_per_worker}")
        self.workers = workers
        self.threads_per_worker = threads_per_worker
        loopback = _is_loopback(address)
        if address is not None and not _reachable(address, CONNECT_TIMEOUT_S):
            raise ConnectionError(
                f"--address {address}: no Ray cluster answered within {CONNECT_TIMEOUT_S:.0f} s "
                "(start one with `ray start --head --port PORT`, or leave out --address)"
            )
        self._ray = _import_ray(loopback)
        if address is None:
            self._ray.init(
                address="local",
                _node_ip_address=LOOPBACK,
                num_cpus=workers,
                include_dashboard=False,
            )
        else:
            self._ray.init(address=address)
        node_ip = self._ray.util.get_node_ip_address()
        if loopback and node_ip != LOOPBACK:
            self.close()
            raise RuntimeError(
                f"Ray took the node address {node_ip}, not {LOOPBACK}, so its servers "
                f"would listen beyond loopback: is {_RAY_CLUSTER_VAR} set to other than 0?"
            )
        self._task = self._ray.remote(num_cpus=1)(_call)

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[T], keys: Sequence[str] | None = None
    ) -> Iterator[tuple[T, Any]]:
        """Submit ``fn(item.spec)`` per item (named after its key), yield them as they
        finish; cancels the unfinished ones if the caller stops early."""
        items = list(items)
        if keys is not None and len(keys) != len(items):
            raise ValueError(f"keys must hold {len(items)} names, got {len(keys)}")
        ray, queue = self._ray, deque(range(len(items)))
        pending: dict[Any, int] = {}
        try:
            while queue or pending:
                while queue and len(pending) < self.workers:
                    i = queue.popleft()
                    task = self._task.options(name=keys[i]) if keys is not None else self._task
                    pending[task.remote(fn, _arg(items[i]), self.threads_per_worker)] = i
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                yield items[pending.pop(ref)], ray.get(ref)
        finally:
            for ref in pending:
                ray.cancel(ref)

    def close(self) -> None:
        """Shut down the local cluster (or disconnect from a joined one)."""
        self._ray.shutdown()

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@dataclass(frozen=True)
class ExecutorOptions:
    """Where a command runs its cells: the ``--executor``, ``--workers`` and ``--address``
    flags (a command nests this config; its fields are flat flags)."""

    executor: Literal["local", "ray"] = "local"
    """run the cells in this process, or as Ray tasks (the ray extra)"""
    workers: int = 2
    """Ray workers (CPUs) of a local cluster; with --address, tasks in flight"""
    address: str | None = None
    """join a running Ray cluster at HOST:PORT instead of starting one (see docs/ray.md)"""

    def __post_init__(self) -> None:
        if self.executor not in ("local", "ray"):
            raise ValueError(f"executor must be local or ray, got {self.executor!r}")
        if isinstance(self.workers, int) and not 1 <= self.workers <= 4096:
            raise ValueError(f"workers must be in [1, 4096], got {self.workers}")
        if self.address is not None and self.executor != "ray":
            raise ValueError("address: only with --executor ray (it names a Ray cluster)")
        if self.address is not None and not _valid_address(self.address):
            raise ValueError(
                f"address must be HOST:PORT with a port in [1, 65535], got {self.address!r}"
            )

    @contextmanager
    def open(self, threads_per_worker: int = 1) -> Iterator[Executor]:
        """The executor these options name (a Ray cluster is shut down on exit)."""
        if self.executor == "local":
            yield LocalExecutor()
            return
        with RayExecutor(self.workers, self.address, max(1, threads_per_worker)) as ex:
            yield ex
