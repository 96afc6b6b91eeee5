"""The pool of planning workers: a fixed number of processes, one plan each at a time.

A plan takes a place (:meth:`WorkerPool.reserve`: running or queued, 503 ``Overloaded``
beyond ``workers + queue_size``), waits for an idle worker and runs there within its
deadline. A plan that outlives the deadline gets its worker killed (SIGKILL) and
replaced (504); a worker that dies is replaced too (503 ``WorkerCrashed``).
"""

from __future__ import annotations

import asyncio
import logging
import struct
from typing import Any

from kdqp.service.errors import (
    DeadlineError,
    OverloadedError,
    ShuttingDownError,
    WorkerCrashedError,
)
from kdqp.service.worker import Progress, Worker

log = logging.getLogger("kdqp.service")

#: What a dead worker's pipe raises.
_PIPE_ERRORS = (asyncio.IncompleteReadError, ConnectionError, OSError, EOFError, struct.error)


class Place:
    """A place taken in the pool (running or queued) for one plan; released once.

    Args:
        pool: The pool it was taken from.
    """

    def __init__(self, pool: WorkerPool) -> None:
        self._pool: WorkerPool | None = pool

    def release(self) -> None:
        """Give the place back (later calls do nothing)."""
        if self._pool is not None:
            self._pool._pending -= 1
            self._pool = None

    @property
    def held(self) -> bool:
        """Whether the place is still taken."""
        return self._pool is not None


class WorkerPool:
    """A fixed number of worker processes, each running one plan at a time.

    Args:
        size: Number of workers.
        queue_size: Plans that may wait for a free worker beyond the running ones.
        timeout: Deadline of one plan [s].
        retry_after: ``Retry-After`` of 503 answers [s].
        start_timeout: Longest start-up of a worker [s].
        warm_up: Workers plan a tiny request before reporting ready.
        memory_mb: Address-space cap of each worker [MB] (0: none).
        role: What the workers are for (``"plan"``, ``"compile"``), in their command line.
    """

    def __init__(self, size: int, *, queue_size: int, timeout: float,
                 retry_after: int = 1, start_timeout: float = 120.0, warm_up: bool = True,
                 memory_mb: int = 0, role: str = "plan") -> None:
        self.size = size
        self.queue_size = queue_size
        self.timeout = timeout
        self.retry_after = retry_after
        self.start_timeout = start_timeout
        self.warm_up = warm_up
        self.memory_mb = memory_mb
        self.role = role
        self.runs = 0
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
        workers = [self._new_worker() for _ in range(self.size)]
        self._workers.update(workers)
        await asyncio.gather(*(w.start(self.start_timeout) for w in workers))
        for worker in workers:
            self._idle.put_nowait(worker)

    def _new_worker(self) -> Worker:
        return Worker(warm_up=self.warm_up, memory_mb=self.memory_mb, role=self.role)

    async def close(self) -> None:
        """Stop every worker (running plans fail with :class:`ShuttingDownError`)."""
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

    def reserve(self) -> Place:
        """Take a place in the pool (running or queued) for one plan.

        Returns:
            The place; :meth:`run` releases it, or the caller with :meth:`Place.release`.

        Raises:
            ShuttingDownError: the pool is closed.
            OverloadedError: every worker is busy and ``queue_size`` plans already wait.
        """
        if self._closed:
            raise ShuttingDownError("the service is shutting down", retry_after=self.retry_after)
        if self._pending >= self.size + self.queue_size:
            raise OverloadedError(f"all {self.size} workers are busy and {self.queue_size} "
                                  "plans are queued; retry later", retry_after=self.retry_after)
        self._pending += 1
        return Place(self)

    async def run(self, message: tuple[Any, ...], *, progress: Progress | None = None,
                  place: Place | None = None) -> tuple[int, memoryview]:
        """Run a message in a worker within the deadline.

        Args:
            message: What to do (:func:`kdqp.service.worker.plan_message` or
                :func:`~kdqp.service.worker.compile_message`).
            progress: Called with ``(done_samples, total_samples)`` as a plan runs.
            place: A place the caller took with :meth:`reserve` (released here), or
                ``None`` to take one now.

        Returns:
            ``(HTTP status, body)``: 200 and the result, or an error answer (the body is a
            view of the worker's message, not a copy).

        Raises:
            OverloadedError, DeadlineError, WorkerCrashedError, ShuttingDownError.
        """
        place = self.reserve() if place is None else place
        try:
            worker = await self._acquire()
            self._busy += 1
            try:
                self.runs += 1
                status, body, retire = await asyncio.wait_for(worker.run(message, progress),
                                                              self.timeout)
            except asyncio.TimeoutError:
                self.timeouts += 1
                await self._replace(worker)
                what, setting = (("plan", "KDQP_PLAN_TIMEOUT_S") if self.role == "plan" else
                                 ("check of the request", "KDQP_COMPILE_TIMEOUT_S"))
                raise DeadlineError(f"the {what} did not finish within {self.timeout:g} s "
                                    f"({setting}); its worker was replaced") from None
            except _PIPE_ERRORS:
                self.crashes += 1
                await self._replace(worker)
                raise WorkerCrashedError(f"the planning worker died "
                                         f"({worker.exit_description()}); it was replaced",
                                         retry_after=self.retry_after) from None
            except BaseException:  # cancelled: the worker's state is unknown
                await self._replace(worker)
                raise
            finally:
                self._busy -= 1
            if retire:  # it ran out of memory: a fresh one takes its place
                await self._replace(worker)
            else:
                self._idle.put_nowait(worker)
            return status, body
        finally:
            place.release()

    async def _acquire(self) -> Worker:
        while True:
            if self._closed:
                raise ShuttingDownError("the service is shutting down",
                                        retry_after=self.retry_after)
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
            worker = self._new_worker()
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


__all__ = ["Place", "WorkerPool"]
