"""Planning worker processes: a small pool, one plan per worker at a time.

Plans are CPU-bound and native code (python-fcl) may hang or crash while holding the
GIL, so plans never run in the server process: each runs in a worker process, a fresh
interpreter (like multiprocessing's ``spawn``, but without re-importing the server's
``__main__``). The server talks to a worker over a socket pair with
:mod:`multiprocessing.connection`'s framing (4-byte big-endian length, then the
message), read and written through :mod:`asyncio` streams so the event loop never blocks
on a worker. The server sends a worker pickled requests; a worker answers with plain
bytes (a one-letter kind, packed integers, the JSON body), never a pickle, so even a
worker subverted through native code cannot run code in the server. A plan that
outlives its deadline gets its worker killed (SIGKILL) and replaced; a worker that dies
gets replaced too.

This module imports only the standard library at the top: it is what a spawned worker
imports first, before it limits BLAS threads and imports :mod:`kdqp`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

log = logging.getLogger("kdqp.server")

#: Progress callback of a running plan: ``(done_samples, total_samples)``.
Progress = Callable[[int, int], None]

#: Directory holding the ``server`` package (put on the workers' ``PYTHONPATH``).
_PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Least interval between two progress messages of a worker [s].
PROGRESS_INTERVAL = 0.05


class PoolError(Exception):
    """A plan could not be run to its end; maps to a structured HTTP error.

    Attributes:
        status: HTTP status of the answer.
        type: ``error.type`` of the answer.
        message: ``error.message`` of the answer.
        retry_after: ``Retry-After`` header [s], or ``None``.
    """

    status = 503
    type = "ServiceUnavailable"

    def __init__(self, message: str, *, retry_after: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after

    def to_dict(self) -> dict[str, Any]:
        """``{"type", "message", "field"}`` of the error body."""
        return {"type": self.type, "message": self.message, "field": None}


class OverloadedError(PoolError):
    """Every worker is busy and the queue is full (503 with ``Retry-After``)."""

    type = "Overloaded"


class WorkerCrashedError(PoolError):
    """The worker died while planning (503 with ``Retry-After``); it has been replaced."""

    type = "WorkerCrashed"


class PlanTimeoutError(PoolError):
    """The plan outlived its deadline; its worker was killed and replaced (504)."""

    status = 504
    type = "PlanTimeout"


class PoolClosedError(PoolError):
    """The service is shutting down (503)."""

    type = "ShuttingDown"


# --------------------------------------------------------------------------- worker side


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (no orphans on a hang)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _apply_hook(hook: str | None) -> None:
    """Simulate a failure of native code (only reachable with ``KDQP_TEST_HOOKS=1``).

    Args:
        hook: ``"hang"`` (block in C holding the GIL), ``"crash"`` (SIGSEGV),
            ``"raise"`` (an unexpected Python exception), ``"sleep:<s>"`` (sleep [s]).
    """
    if not hook:
        return
    if hook == "hang":
        import ctypes

        ctypes.PyDLL(None).pause()  # native call that keeps the GIL
    elif hook == "crash":
        os.kill(os.getpid(), signal.SIGSEGV)
        time.sleep(10)
    elif hook == "raise":
        raise RuntimeError("simulated internal failure")
    elif hook.startswith("sleep:"):
        time.sleep(min(max(float(hook[6:]), 0.0), 60.0))


def _error_body(kind: str, message: str, field: str | None = None) -> bytes:
    return json.dumps({"error": {"type": kind, "message": message, "field": field}}).encode()


def _plan(request: dict[str, Any], hook: str | None, conn: Connection) -> tuple[int, bytes]:
    """Run one plan: ``(HTTP status, JSON body)``."""
    from kdqp.api import plan
    from kdqp.errors import KdqpError
    from kdqp.schemas import PlanResult

    last = 0.0

    def progress(done: int, total: int) -> None:
        nonlocal last
        now = time.monotonic()
        if done >= total or now - last >= PROGRESS_INTERVAL:
            last = now
            conn.send_bytes(b"P" + struct.pack("!qq", int(done), int(total)))

    try:
        _apply_hook(hook)
        result = plan(request, progress=progress)
        return 200, PlanResult.__pydantic_serializer__.to_json(result)
    except KdqpError as exc:
        return 422, json.dumps({"error": exc.to_dict()}).encode()
    except Exception as exc:  # a bug or an input the core did not foresee
        log.exception("plan failed")
        return 422, _error_body("PlanError", f"{type(exc).__name__}: {exc}"[:2000])


def worker_main_fd(fd: int, warm_up: bool = True) -> None:
    """Entry point of a worker interpreter: :func:`worker_main` on socket ``fd``."""
    worker_main(Connection(fd), warm_up)


def worker_main(conn: Connection, warm_up: bool = True) -> None:
    """Entry point of a worker process: plan requests until the pipe closes.

    Args:
        conn: The worker's end of the pipe.
        warm_up: Run a tiny plan before reporting ready (first plans are slower).
    """
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops its workers itself
    import kdqp  # noqa: F401  (the expensive import happens before "ready")

    if warm_up:
        with contextlib.suppress(Exception):
            from kdqp.api import plan
            from kdqp.paper import paper_request

            plan(paper_request(dt=0.5, waypoints=8))
    conn.send_bytes(b"R" + struct.pack("!q", os.getpid()))
    while True:
        try:
            message = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return
        if message is None:
            return
        request, hook = message
        status, body = _plan(request, hook, conn)
        try:
            conn.send_bytes(b"D" + struct.pack("!H", status) + body)
        except OSError:
            return


# --------------------------------------------------------------------------- server side


class Worker:
    """One worker process (a fresh interpreter) and the server's end of its socket pair.

    Args:
        warm_up: Forwarded to :func:`worker_main`.
    """

    def __init__(self, *, warm_up: bool = True) -> None:
        parent, child = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([_PACKAGE_ROOT, *filter(None, [env.get("PYTHONPATH")])])
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        code = (f"from server.workers import worker_main_fd; "
                f"worker_main_fd({child.fileno()}, {warm_up!r})")
        self.process = subprocess.Popen([sys.executable, "-c", code], pass_fds=[child.fileno()],
                                        env=env, stdin=subprocess.DEVNULL,
                                        start_new_session=False)
        child.close()
        self._sock = parent
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self.pid: int = self.process.pid

    async def start(self, timeout: float) -> None:
        """Wait until the worker reports ready.

        Args:
            timeout: Longest wait [s].
        """
        self._reader, self._writer = await asyncio.open_unix_connection(sock=self._sock)
        message = await asyncio.wait_for(self._recv(), timeout)
        if message[0] != "ready":
            raise RuntimeError(f"unexpected first message from a worker: {message[0]!r}")

    @property
    def alive(self) -> bool:
        """Whether the process runs."""
        return self.process.poll() is None

    async def _recv(self) -> tuple[Any, ...]:
        assert self._reader is not None
        (size,) = struct.unpack("!i", await self._reader.readexactly(4))
        if size == -1:
            (size,) = struct.unpack("!Q", await self._reader.readexactly(8))
        data = await self._reader.readexactly(size)
        kind, payload = data[:1], data[1:]
        if kind == b"P":
            return ("progress", *struct.unpack("!qq", payload))
        if kind == b"R":
            return ("ready", *struct.unpack("!q", payload))
        if kind == b"D":
            return ("result", struct.unpack("!H", payload[:2])[0], payload[2:])
        raise ConnectionError(f"unknown message {kind!r} from a worker")

    async def _send(self, obj: Any) -> None:
        assert self._writer is not None
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        if len(data) > 0x7FFFFFFF:
            header = struct.pack("!i", -1) + struct.pack("!Q", len(data))
        else:
            header = struct.pack("!i", len(data))
        self._writer.write(header + data)
        await self._writer.drain()

    async def run(self, request: dict[str, Any], hook: str | None,
                  progress: Progress | None) -> tuple[int, bytes]:
        """Send a plan and wait for its answer (no deadline here).

        Returns:
            ``(HTTP status, JSON body)``.
        """
        await self._send((request, hook))
        while True:
            message = await self._recv()
            if message[0] == "progress":
                if progress is not None:
                    progress(message[1], message[2])
                continue
            return int(message[1]), bytes(message[2])

    async def kill(self) -> None:
        """SIGKILL the process, close the pipe and reap the process."""
        with contextlib.suppress(Exception):
            self.process.kill()
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
        else:
            self._sock.close()
        for _ in range(500):
            if self.process.poll() is not None:
                break
            await asyncio.sleep(0.01)

    def exit_description(self) -> str:
        """How the process ended (``"signal 11"``, ``"exit code 1"``), or ``"running"``."""
        code = self.process.poll()
        if code is None:
            return "running"
        return f"signal {-code}" if code < 0 else f"exit code {code}"


class WorkerPool:
    """A fixed number of worker processes, each running one plan at a time.

    Args:
        size: Number of workers.
        queue_size: Plans that may wait for a free worker beyond the running ones.
        timeout: Deadline of one plan [s].
        retry_after: ``Retry-After`` of 503 answers [s].
        start_timeout: Longest start-up of a worker [s].
        warm_up: Workers plan a tiny request before reporting ready.
    """

    def __init__(self, size: int, *, queue_size: int, timeout: float,
                 retry_after: int = 1,
                 start_timeout: float = 120.0, warm_up: bool = True) -> None:
        self.size = size
        self.queue_size = queue_size
        self.timeout = timeout
        self.retry_after = retry_after
        self.start_timeout = start_timeout
        self.warm_up = warm_up
        self._idle: asyncio.Queue[Worker] = asyncio.Queue()
        self._workers: set[Worker] = set()
        self._pending = 0
        self._busy = 0
        self._closed = False
        self._tasks: set[asyncio.Task[None]] = set()
        self.replaced = 0
        self.timeouts = 0
        self.crashes = 0

    async def start(self) -> None:
        """Start every worker and wait until all are ready."""
        workers = [Worker(warm_up=self.warm_up) for _ in range(self.size)]
        self._workers.update(workers)
        await asyncio.gather(*(w.start(self.start_timeout) for w in workers))
        for worker in workers:
            self._idle.put_nowait(worker)

    async def close(self) -> None:
        """Stop every worker (running plans fail with :class:`PoolClosedError`)."""
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*(w.kill() for w in list(self._workers)), return_exceptions=True)
        self._workers.clear()

    def stats(self) -> dict[str, int]:
        """Worker counts for ``/v1/health``."""
        return {"workers": self.size, "alive": sum(w.alive for w in self._workers),
                "idle": self._idle.qsize(), "busy": self._busy,
                "queued": max(self._pending - self._busy, 0), "replaced": self.replaced,
                "timeouts": self.timeouts, "crashes": self.crashes}

    def reserve(self) -> None:
        """Take a place in the pool (running or queued) for one plan.

        Raises:
            PoolClosedError: the pool is closed.
            OverloadedError: every worker is busy and ``queue_size`` plans already wait.
        """
        if self._closed:
            raise PoolClosedError("the service is shutting down", retry_after=self.retry_after)
        if self._pending >= self.size + self.queue_size:
            raise OverloadedError(f"all {self.size} workers are busy and {self.queue_size} plans "
                             "are queued; retry later", retry_after=self.retry_after)
        self._pending += 1

    def release(self) -> None:
        """Give back a place taken by :meth:`reserve` without running a plan."""
        self._pending -= 1

    async def run(self, request: dict[str, Any], *, hook: str | None = None,
                  progress: Progress | None = None, reserved: bool = False) -> tuple[int, bytes]:
        """Run a plan in a worker within the deadline.

        Args:
            request: A validated request document.
            hook: Test hook name (see :func:`_apply_hook`), or ``None``.
            progress: Called with ``(done_samples, total_samples)`` as the plan runs.
            reserved: The caller already holds a place from :meth:`reserve`.

        Returns:
            ``(HTTP status, JSON body)``: 200 and the result, or 422 and an error.

        Raises:
            OverloadedError, PlanTimeoutError, WorkerCrashedError, PoolClosedError.
        """
        if not reserved:
            self.reserve()
        try:
            worker = await self._acquire()
            self._busy += 1
            try:
                answer = await asyncio.wait_for(worker.run(request, hook, progress), self.timeout)
            except asyncio.TimeoutError:
                self.timeouts += 1
                await self._replace(worker)
                raise PlanTimeoutError(f"the plan did not finish within {self.timeout:g} s "
                                  "(KDQP_PLAN_TIMEOUT_S); its worker was replaced") from None
            except (asyncio.IncompleteReadError, ConnectionError, OSError, EOFError,
                    struct.error):
                self.crashes += 1
                await self._replace(worker)
                raise WorkerCrashedError(f"the planning worker died ({worker.exit_description()}); "
                                    "it was replaced", retry_after=self.retry_after) from None
            except BaseException:  # cancelled: the worker's state is unknown
                await self._replace(worker)
                raise
            finally:
                self._busy -= 1
            self._idle.put_nowait(worker)
            return answer
        finally:
            self._pending -= 1

    async def _acquire(self) -> Worker:
        while True:
            if self._closed:
                raise PoolClosedError("the service is shutting down", retry_after=self.retry_after)
            worker = await self._idle.get()
            if worker.alive:
                return worker
            log.warning("worker %s died while idle (%s)", worker.pid, worker.exit_description())
            self.crashes += 1
            await self._replace(worker)

    async def _replace(self, worker: Worker) -> None:
        """Kill ``worker`` and start another one in the background."""
        self._workers.discard(worker)
        await worker.kill()
        if self._closed:
            return
        self.replaced += 1
        task = asyncio.get_running_loop().create_task(self._spawn())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _spawn(self) -> None:
        delay = 0.5
        while not self._closed:
            worker = Worker(warm_up=self.warm_up)
            self._workers.add(worker)
            try:
                await worker.start(self.start_timeout)
            except (Exception, asyncio.CancelledError) as exc:
                self._workers.discard(worker)
                await worker.kill()
                if isinstance(exc, asyncio.CancelledError):
                    raise
                log.error("a replacement worker failed to start: %s", exc)
                await asyncio.sleep(delay)
                delay = min(delay * 2, 30.0)
                continue
            if self._closed:
                await worker.kill()
                return
            self._idle.put_nowait(worker)
            return
