"""Where independent tasks run: in this process, or on Dask (a local cluster of worker processes, or an
existing cluster). ``batch``, ``compare`` and tiled processing use only this interface.

    with make_executor(workers=2) as ex:
        for key, ok, value in ex.map_unordered(fn, {"a": (1,), "b": (2,)}):
            ...

A task's exception comes back as ``ok=False`` with the exception as ``value`` (a worker that died counts as
one); the caller decides what a failure means.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from typing import Any, Callable, Dict, Iterator, Optional, Tuple

from cmgpipe.core.errors import CmgpipeError, ConfigError

log = logging.getLogger(__name__)
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"


class _Executor:
    """What every executor shares: ``map_unordered`` over ``submit``/``next_done``/``outcome``, and use as a
    context manager."""

    workers = 1
    dashboard_link: Optional[str] = None

    def map_unordered(self, fn: Callable, items: Dict[Any, tuple], window: int = 0):
        return _map_unordered(self, fn, items, window)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class InProcess(_Executor):
    """Runs each task here, one after the other (the default for one job)."""

    name = "in-process"

    def __init__(self):
        self._submitted = 0

    def submit(self, fn: Callable, *args) -> "_Deferred":
        self._submitted += 1
        return _Deferred(self._submitted, fn, args)

    def next_done(self, pending: set) -> "_Deferred":
        """Runs the oldest pending task and returns it."""
        task = min(pending, key=lambda t: t.order)
        task.run()
        return task

    @staticmethod
    def outcome(task) -> Tuple[bool, Any]:
        return task.ok, task.value


class _Deferred:
    def __init__(self, order: int, fn, args):
        self.order, self.fn, self.args = order, fn, args
        self.ok, self.value = None, None

    def run(self):
        try:
            self.ok, self.value = True, self.fn(*self.args)
        except Exception as e:  # the caller gets the failure as a value
            self.ok, self.value = False, e


class DaskExecutor(_Executor):
    """Tasks on a Dask cluster: a ``LocalCluster`` of ``workers`` single-threaded processes, or the
    scheduler at ``address`` (``tcp://HOST:PORT``). Workers keep their imports and caches (CMG-Net weights
    load once per worker process)."""

    name = "dask"

    def __init__(self, workers: Optional[int] = None, address: Optional[str] = None):
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover
            raise ConfigError("a Dask executor needs the 'distributed' package") from None
        # distributed sets its loggers to INFO on import; its chatter is shown only from warnings up
        logging.getLogger("distributed").setLevel(logging.WARNING)
        self._cluster = None
        if address:
            try:
                self.client = Client(address, timeout="10s")
            except (OSError, TimeoutError) as e:
                raise ConfigError(f"cannot reach the Dask scheduler at {address}: {e}") from None
        else:
            self._cluster = _local_cluster(LocalCluster, int(workers or 1))
            self.client = Client(self._cluster)
        self.workers = max(1, len(self.client.scheduler_info().get("workers", {})) or int(workers or 1))
        self.dashboard_link = _dashboard(self.client)

    def submit(self, fn: Callable, *args):
        """Large array arguments are scattered to the workers first (not embedded in the task graph)."""
        args = [self.client.scatter(a, hash=False) if _large(a) else a for a in args]
        return self.client.submit(fn, *args, pure=False)

    def next_done(self, pending: set):
        from distributed import wait

        done = wait(list(pending), return_when="FIRST_COMPLETED").done
        return next(iter(done))

    @staticmethod
    def outcome(future) -> Tuple[bool, Any]:
        if future.status == "finished":
            return True, future.result()
        try:
            return False, future.exception()
        except Exception as e:  # a cancelled future raises here
            return False, e

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def _local_cluster(cluster_cls, workers: int, tries: int = 2):
    """A local Dask cluster of ``workers`` single-threaded worker processes. A worker that dies while the
    cluster starts (killed, out of memory) fails the whole start in ``distributed``; the start is tried
    ``tries`` times, then reported in one line."""
    last: Optional[Exception] = None
    for attempt in range(tries):
        try:
            return cluster_cls(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
                silence_logs=logging.ERROR,
            )
        except RuntimeError as e:  # "Nanny failed to start."
            log.warning("dask: the local cluster did not start (%s); attempt %d of %d", e, attempt + 1, tries)
            last = e
    raise CmgpipeError(f"dask: could not start {workers} local worker(s): {last}")


def _large(a) -> bool:
    import numpy as np

    return isinstance(a, np.ndarray) and a.nbytes > 1_000_000


def _dashboard(client) -> Optional[str]:
    try:
        import bokeh  # noqa: F401  (the dashboard needs it)
    except ImportError:
        return None
    return client.dashboard_link


def _map_unordered(ex, fn: Callable, items: Dict[Any, tuple], window: int = 0) -> Iterator[tuple]:
    """(key, ok, value) for ``fn(*items[key])`` as each finishes; at most ``window`` tasks are in flight
    (0: twice the workers), so the arguments of queued tasks are not all held at once."""
    queue = deque(items.items())
    window = window or 2 * ex.workers
    pending: Dict[Any, Any] = {}
    while queue or pending:
        while queue and len(pending) < window:
            key, args = queue.popleft()
            pending[ex.submit(fn, *args)] = key
        task = ex.next_done(set(pending))
        key = pending.pop(task)
        ok, value = ex.outcome(task)
        yield key, ok, value


def run_pending(
    fn: Callable, todo: Dict[Any, tuple], total: int, unit: str, executor=None, progress: bool = False
) -> Iterator[tuple]:
    """``map_unordered(fn, todo)`` with one progress meter over ``total`` items, of which ``total −
    len(todo)`` are done already (a resumed run) → (key, ok, value) as each finishes."""
    from cmgpipe.core.progress import Meter

    meter = Meter(total, f"{unit}s", unit, bar=progress, done=total - len(todo))
    try:
        for key, ok, value in (executor or InProcess()).map_unordered(fn, todo):
            meter.update(1)
            yield key, ok, value
    finally:
        meter.close()


def make_executor(workers: int = 1, scheduler: Optional[str] = None):
    """The executor the options ask for: ``scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``) → that cluster;
    ``workers`` > 1 → a local Dask cluster of that many processes; else in-process."""
    address = scheduler or os.environ.get(SCHEDULER_ENV)
    if address:
        return DaskExecutor(address=address)
    if int(workers) > 1:
        return DaskExecutor(workers=int(workers))
    return InProcess()


def describe(ex) -> str:
    """One line for the log: where the tasks run."""
    if isinstance(ex, InProcess):
        return "running in this process"
    where = ex.client.scheduler.address if ex.client.scheduler else "?"
    line = f"running on Dask at {where} ({ex.workers} workers)"
    return line + (f"; dashboard {ex.dashboard_link}" if ex.dashboard_link else "")
