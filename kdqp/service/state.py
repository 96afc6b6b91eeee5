"""The state of a running service: its settings, worker pool and jobs."""

from __future__ import annotations

import asyncio
import contextlib
import logging

from starlette.requests import Request

from kdqp.service.admission import Admitted
from kdqp.service.errors import ServiceError
from kdqp.service.jobs import JobStore
from kdqp.service.pool import Place, WorkerPool
from kdqp.service.settings import Settings
from kdqp.service.worker import plan_message

log = logging.getLogger("kdqp.service")

#: Interval between two checks that the client of a running plan is still there [s].
DISCONNECT_POLL_S = 0.5

#: Header that selects a simulated failure when ``KDQP_TEST_HOOKS=1``.
TEST_HOOK_HEADER = "x-kdqp-test-hook"
_HOOKS = ("hang", "crash", "raise")


class Service:
    """State of a running service: settings, worker pool and jobs.

    Args:
        settings: The configuration.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.pool = WorkerPool(settings.workers, queue_size=settings.queue_size,
                               timeout=settings.plan_timeout_s,
                               retry_after=settings.retry_after_s,
                               memory_mb=settings.worker_memory_mb)
        # admission runs in its own workers: validation holds the GIL for long
        self.compilers = WorkerPool(settings.compile_workers, queue_size=1 << 20,
                                    timeout=settings.compile_timeout_s,
                                    retry_after=settings.retry_after_s,
                                    memory_mb=settings.worker_memory_mb, role="compile")
        self.jobs = JobStore(self.pool, max_jobs=settings.max_jobs, ttl=settings.job_ttl_s,
                             retry_after=settings.retry_after_s,
                             store_bytes=settings.job_store_mb * 2**20)
        self.started = False

    async def start(self) -> None:
        """Start the workers."""
        await asyncio.gather(self.pool.start(), self.compilers.start())
        self.started = True

    async def stop(self) -> None:
        """Cancel jobs and stop the workers."""
        await self.jobs.close()
        await asyncio.gather(self.pool.close(), self.compilers.close())

    def hook(self, request: Request) -> str | None:
        """The test hook of a request (``None`` unless ``KDQP_TEST_HOOKS=1``)."""
        if not self.settings.test_hooks:
            return None
        value = request.headers.get(TEST_HOOK_HEADER)
        if value is None:
            return None
        if value in _HOOKS:
            return value
        if value.startswith(("sleep:", "alloc:")):
            try:
                float(value[6:])
            except ValueError:
                return None
            return value
        return None

    async def run_while_connected(self, request: Request, payload: Admitted,
                                  request_id: str | None = None,
                                  place: Place | None = None) -> tuple[int, memoryview] | None:
        """Run a plan in the pool, abandoning it if the client disconnects.

        A plan whose client has gone leaves the queue, or has its worker replaced, so
        that it does not hold a place nobody waits for.

        Args:
            request: The HTTP request (for the disconnect checks and the test hook).
            payload: The admitted request.
            request_id: Its id.
            place: Its place in the pool (:meth:`WorkerPool.reserve`), released here.

        Returns:
            ``(status, body)``, or ``None`` when the client disconnected first.
        """
        place = self.pool.reserve() if place is None else place
        message = plan_message(payload.blob, self.hook(request), request_id)
        task = asyncio.ensure_future(self.pool.run(message, place=place))
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=DISCONNECT_POLL_S)
                if done:
                    return task.result()
                if await request.is_disconnected():
                    log.info("client disconnected; plan abandoned (request_id %s)", request_id)
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError, ServiceError):
                        await task
                    return None
        finally:
            if not task.done():  # this request itself was cancelled
                task.cancel()
            place.release()  # in case the task was cancelled before it started


__all__ = ["TEST_HOOK_HEADER", "Service"]
