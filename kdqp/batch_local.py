"""The ``"local"`` executor of :func:`kdqp.batch`: worker processes on this machine.

Each worker is a fresh interpreter (``python -c``, like multiprocessing's ``spawn`` but
without re-running the caller's ``__main__``) with one BLAS thread, connected by a
socket pair with :mod:`multiprocessing.connection` framing. The parent hands each idle
worker one request and the batch's ``reduce`` function (pickled: the parent trusts
itself); the worker answers with plain
bytes, a JSON head ``[status, elapsed_s]``, a newline, then the result or error JSON.

* A plan running longer than ``deadline_s`` gets its worker killed (SIGKILL) and
  replaced; the request is reported as ``PlanTimeout``.
* A worker that dies while planning is replaced and its request started again, at
  most ``max_retries`` times, then reported as ``WorkerCrashed``.
* Closing the run kills every worker (running plans stop, queued requests are dropped).
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Generator, Iterable, Iterator
from multiprocessing.connection import Connection, wait

from kdqp.batch import (
    BatchResult,
    Item,
    Reducer,
    decode,
    error_record,
    failed,
    timeout_record,
)
from kdqp.errors import KdqpError

#: Longest start-up of a worker (interpreter, imports, warm-up plan) [s].
START_TIMEOUT_S = 120.0
#: Longest wait between two checks of deadlines and cancellation [s].
POLL_S = 0.2
#: Workers in a row that may die before reporting ready before the run gives up.
MAX_START_FAILURES = 3

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def worker_main(fd: int) -> None:
    """Entry point of a worker interpreter: plan requests from socket ``fd`` until EOF."""
    if sys.platform.startswith("linux"):  # die with the parent (no orphans)
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops its workers itself
    conn = Connection(fd)
    from kdqp.batch import plan_payload
    from kdqp.paper import paper_request

    plan_payload(paper_request(dt=0.5, waypoints=8))  # warm-up: lazy imports, caches
    conn.send_bytes(b"R")
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return
        tic = time.perf_counter()
        payload, reduce = pickle.loads(data)
        status, body = plan_payload(payload, reduce=reduce)
        head = json.dumps([status, time.perf_counter() - tic]).encode()
        try:
            conn.send_bytes(head + b"\n" + body)
        except OSError:
            return


class Worker:
    """One worker process and the parent's end of its socket pair."""

    def __init__(self) -> None:
        parent, child = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([_ROOT, *filter(None, [env.get("PYTHONPATH")])])
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        code = f"from kdqp.batch_local import worker_main; worker_main({child.fileno()})"
        # A session of its own, like Ray's workers: with the kernel's autogroup
        # scheduling, workers left in the caller's session share that one session's CPU
        # share, so on a busy machine 2 workers ran no faster than 1. Ctrl-C still stops
        # them: the parent kills its workers, and they die with it (PR_SET_PDEATHSIG).
        self.process = subprocess.Popen([sys.executable, "-c", code], pass_fds=[child.fileno()],
                                        env=env, stdin=subprocess.DEVNULL,
                                        start_new_session=True)
        child.close()
        self.conn = Connection(parent.detach())
        self.spawned = time.monotonic()
        self.ready = False
        self.item: Item | None = None
        self.started = 0.0

    def send(self, item: Item, data: bytes) -> None:
        """Start a plan of ``item`` pickled as ``data`` (a send to a dead worker is
        noticed as its EOF)."""
        self.item = item
        item.attempts += 1
        self.started = time.monotonic()
        with contextlib.suppress(OSError):
            self.conn.send_bytes(data)

    def kill(self) -> str:
        """SIGKILL and reap the process; returns how it ended (``"signal 9"``)."""
        with contextlib.suppress(Exception):
            self.process.kill()
        self.conn.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=10)
        code = self.process.poll()
        if code is None:  # pragma: no cover - SIGKILL is not refused
            return "still running"
        return f"signal {-code}" if code < 0 else f"exit code {code}"


class LocalPool:
    """Fixed number of workers, one plan each at a time.

    Args:
        size: Number of workers.
        deadline_s: Wall-time limit of a plan [s], or ``None``.
        max_retries: Restarts of a request whose worker died.
    """

    def __init__(self, size: int, deadline_s: float | None, max_retries: int,
                 reduce: Reducer | None = None) -> None:
        self.size = size
        self.reduce = reduce
        self.deadline_s = deadline_s
        self.max_retries = max_retries
        self.workers: list[Worker] = []
        self.retry: deque[Item] = deque()
        self.source: Iterator[Item] = iter(())
        self.exhausted = False
        self.start_failures = 0

    def run(self, items: Iterable[Item], cancel: threading.Event) -> Iterator[BatchResult]:
        """Plan every item; yield results as they finish, until done or cancelled."""
        while len(self.workers) < self.size:  # one by one: close() kills those started
            self.workers.append(Worker())
        self.source = iter(items)
        while not cancel.is_set():
            yield from self._feed()
            if self.exhausted and not self.retry and all(w.item is None for w in self.workers):
                return
            finished = list(self._collect())
            yield from self._feed()  # idle workers get work before the caller runs
            yield from finished

    def close(self) -> None:
        """Kill every worker."""
        for worker in self.workers:
            worker.kill()

    def _take(self) -> Item | None:
        if self.retry:
            return self.retry.popleft()
        if self.exhausted:
            return None
        item = next(self.source, None)
        self.exhausted = item is None
        return item

    def _feed(self) -> Iterator[BatchResult]:
        for worker in self.workers:
            while worker.ready and worker.item is None:
                item = self._take()
                if item is None:
                    return
                if item.error is not None:
                    yield failed(item, item.error)
                    continue
                try:
                    data = pickle.dumps((item.payload, self.reduce),
                                        protocol=pickle.HIGHEST_PROTOCOL)
                except Exception as exc:  # an object that cannot travel to a worker
                    yield failed(item, error_record("RequestError", "request: cannot be sent "
                                                    f"to a worker ({type(exc).__name__})",
                                                    "request"))
                    continue
                worker.send(item, data)

    def _timeout(self) -> float:
        if self.deadline_s is None:
            return POLL_S
        now = time.monotonic()
        left = [w.started + self.deadline_s - now for w in self.workers if w.item is not None]
        return min([POLL_S, *left]) if left else POLL_S

    def _collect(self) -> Iterator[BatchResult]:
        by_conn = {w.conn: w for w in self.workers}
        for conn in wait(list(by_conn), max(self._timeout(), 0.0)):
            worker = by_conn[conn]  # type: ignore[index]
            try:
                data = worker.conn.recv_bytes()
            except (EOFError, OSError):
                yield from self._died(worker)
                continue
            if data == b"R":
                worker.ready = True
                self.start_failures = 0
                continue
            head, _, body = data.partition(b"\n")
            status, elapsed = json.loads(head)
            item, worker.item = worker.item, None
            assert item is not None
            yield decode(item, status, body, float(elapsed), self.reduce is not None)
        yield from self._overruns()

    def _replace(self, worker: Worker) -> str:
        how = worker.kill()
        self.workers[self.workers.index(worker)] = Worker()
        return how

    def _died(self, worker: Worker) -> Iterator[BatchResult]:
        item = worker.item
        how = self._replace(worker)
        if not worker.ready:
            self.start_failures += 1
            if self.start_failures > MAX_START_FAILURES:
                raise KdqpError(f"batch worker processes die while starting ({how}); run "
                                "`python -c 'import kdqp'` to see why")
        if item is None:
            return
        if item.attempts > self.max_retries:
            yield failed(item, error_record(
                "WorkerCrashed", f"the worker died while planning ({how}), "
                f"{item.attempts} attempt(s)"))
        else:
            self.retry.append(item)

    def _overruns(self) -> Iterator[BatchResult]:
        now = time.monotonic()
        for worker in list(self.workers):
            if not worker.ready and now - worker.spawned > START_TIMEOUT_S:
                self._replace(worker)
                self.start_failures += 1
                if self.start_failures > MAX_START_FAILURES:
                    raise KdqpError(f"batch workers did not start within {START_TIMEOUT_S} s")
            item = worker.item
            if item is None or self.deadline_s is None:
                continue
            if now - worker.started > self.deadline_s:
                self._replace(worker)
                yield failed(item, timeout_record(self.deadline_s), now - worker.started)


def run_local(items: Iterable[Item], cancel: threading.Event, *, workers: int | None,
              deadline_s: float | None, max_retries: int, total: int | None,
              reduce: Reducer | None = None) -> Generator[BatchResult, None, None]:
    """Run a batch on local worker processes (see :func:`kdqp.batch.batch`)."""
    size = workers or usable_cpus()
    if total is not None:
        size = max(1, min(size, total))
    if total == 0:
        return
    pool = LocalPool(size, deadline_s, max_retries, reduce)
    try:
        yield from pool.run(items, cancel)
    finally:
        pool.close()
