"""The jobs API's store: plans that run in the background and report progress.

A job is created by ``POST /v1/plans`` and polled with ``GET /v1/plans/{id}`` until its
state is ``done`` (the plan result is included), ``failed`` (the error and the status
``POST /v1/plan`` would have answered) or ``cancelled``. Finished jobs are kept
``job_ttl_s`` seconds; at most ``max_jobs`` jobs are kept (the oldest finished jobs are
dropped first; when every kept job is unfinished, a new one is refused with 503).

Results are not kept in memory: they go to a :class:`~kdqp.service.results.ResultStore`
on disk, within ``KDQP_JOB_STORE_MB`` (the oldest results, and their jobs, are evicted
first; a result larger than the whole store fails its job with 413), and a poll streams
its job's result from there (:meth:`JobStore.answer`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from fastapi.responses import Response, StreamingResponse

from kdqp.schemas import PlanRequest
from kdqp.service.admission import Admitted
from kdqp.service.errors import ServiceError, envelope, internal_answer
from kdqp.service.pool import Place, WorkerPool
from kdqp.service.results import ResultReader, ResultStore, ResultTooLargeError
from kdqp.service.views import JobState
from kdqp.service.worker import plan_message

log = logging.getLogger("kdqp.service")

@dataclass
class Job:
    """One job (server side)."""

    id: str
    created_at: float
    state: JobState = "queued"
    done_samples: int = 0
    total_samples: int = 0
    finished_at: float | None = None
    finished_mono: float | None = None
    error: dict[str, Any] | None = None
    error_status: int | None = None
    task: asyncio.Task[None] | None = field(default=None, repr=False)
    entered: bool = False
    place: Place | None = field(default=None, repr=False)
    request: bytes | None = field(default=None, repr=False)  # its JSON, until the job ends
    results: ResultStore | None = field(default=None, repr=False)

    @property
    def finished(self) -> bool:
        """Whether the job ended (done, failed or cancelled)."""
        return self.state in ("done", "failed", "cancelled")

    @property
    def problem(self) -> StoredRequest | None:
        """Once done, the job's request read back from the store (``.request``, for the
        viewer page); else ``None``. A finished job keeps nothing of it in memory.
        """
        if self.state == "done" and self.results is not None and self.id in self.results:
            return StoredRequest(self.results, self.id)
        return None

    @property
    def body(self) -> bytes | None:
        """The result's JSON, read whole from the store (``None`` until done)."""
        if self.state != "done" or self.results is None:
            return None
        return self.results.read(self.id)

    def head(self) -> bytes:
        """The :class:`JobView` JSON up to its ``result`` value (``b'{..., "result": '``)."""
        head = {"id": self.id, "state": self.state, "done_samples": self.done_samples,
                "total_samples": self.total_samples, "created_at": self.created_at,
                "finished_at": self.finished_at, "error": self.error,
                "error_status": self.error_status}
        return json.dumps(head).encode()[:-1] + b', "result": '

    def to_json(self) -> bytes:
        """The :class:`JobView` JSON (the result is spliced in without re-encoding)."""
        body = self.body
        return self.head() + (b"null" if body is None else body) + b"}"


class StoredRequest:
    """The request of a done job, kept on disk beside its result.

    Args:
        results: The store.
        key: The job's id.
    """

    def __init__(self, results: ResultStore, key: str) -> None:
        self._results = results
        self._key = key

    @property
    def request(self) -> PlanRequest | None:
        """The validated request (read and parsed on each access), or ``None`` if evicted."""
        data = self._results.read_extra(self._key)
        return None if not data else PlanRequest.model_validate_json(data)


async def _stream(head: bytes, reader: ResultReader) -> AsyncIterator[bytes]:
    yield head
    async for chunk in reader.chunks():
        yield chunk
    yield b"}"


class JobStore:
    """Jobs by id, with time-to-live and cap.

    Args:
        pool: The worker pool the plans run in.
        max_jobs: Most jobs kept.
        ttl: How long a finished job is kept [s].
        retry_after: ``Retry-After`` of a refusal [s].
        store_bytes: Budget of the results on disk [bytes] (``KDQP_JOB_STORE_MB``).
    """

    def __init__(self, pool: WorkerPool, *, max_jobs: int, ttl: float,
                 retry_after: int = 1, store_bytes: int = 1 << 30) -> None:
        self.pool = pool
        self.max_jobs = max_jobs
        self.ttl = ttl
        self.retry_after = retry_after
        self.results = ResultStore(store_bytes)
        self._jobs: dict[str, Job] = {}

    def __len__(self) -> int:
        return len(self._jobs)

    def purge(self) -> None:
        """Drop finished jobs older than the TTL."""
        now = time.monotonic()
        for key in [k for k, j in self._jobs.items()
                    if j.finished_mono is not None and now - j.finished_mono > self.ttl]:
            self._drop(key)

    def _drop(self, key: str) -> None:
        self._jobs.pop(key, None)
        self.results.discard(key)

    def reserve(self) -> Place:
        """Make room for one more job and take its place in the pool (before admission).

        Raises:
            ServiceError: 503 when the cap holds only unfinished jobs, or the pool is full.
        """
        self.purge()
        if len(self._jobs) >= self.max_jobs:
            finished = sorted((j for j in self._jobs.values() if j.finished),
                              key=lambda j: j.finished_mono or 0.0)
            if not finished:
                raise ServiceError(f"{self.max_jobs} unfinished jobs are kept (KDQP_MAX_JOBS); "
                                   "retry later", retry_after=self.retry_after)
            self._drop(finished[0].id)
        return self.pool.reserve()

    def create(self, payload: Admitted, place: Place | None = None, hook: str | None = None,
               request_id: str | None = None) -> Job:
        """Start a job for an admitted request.

        Args:
            payload: The admitted request (:func:`kdqp.service.admission.admit`).
            place: Its place from :meth:`reserve` (``None``: reserve now).
            hook: Test hook, or ``None``.
            request_id: Id of the creating HTTP request (logged on an unexpected error).

        Raises:
            ServiceError: 503 when the cap holds only unfinished jobs or the pool is full.
        """
        place = self.reserve() if place is None else place
        job = Job(id=uuid.uuid4().hex, created_at=time.time(), request=payload.request,
                  place=place,
                  results=self.results)
        self._jobs[job.id] = job
        job.task = asyncio.get_running_loop().create_task(
            self._run(job, plan_message(payload.blob, hook, request_id), request_id))
        return job

    def get(self, job_id: str) -> Job | None:
        """The job, or ``None`` when unknown or expired."""
        self.purge()
        return self._jobs.get(job_id)

    def answer(self, job: Job, status_code: int = 200) -> Response:
        """The :class:`JobView` answer of ``job``, its result streamed from the store."""
        reader = self.results.reader(job.id) if job.state == "done" else None
        if reader is None:
            return Response(job.to_json(), status_code=status_code,
                            media_type="application/json")
        head = job.head()
        return StreamingResponse(_stream(head, reader), status_code=status_code,
                                 media_type="application/json",
                                 headers={"Content-Length": str(len(head) + reader.size + 1)})

    async def cancel(self, job_id: str) -> Job | None:
        """Cancel a job (its worker is replaced if it was planning)."""
        job = self.get(job_id)
        if job is None:
            return None
        if not job.finished and job.task is not None:
            job.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await job.task
        self._ended_unstarted(job)
        return job

    def _ended_unstarted(self, job: Job) -> None:
        """Account for a job cancelled before its coroutine ran."""
        if job.entered or job.finished:
            return
        job.entered = True
        if job.place is not None:
            job.place.release()
        job.state = "cancelled"
        job.finished_at, job.finished_mono = time.time(), time.monotonic()

    async def close(self) -> None:
        """Cancel every unfinished job and forget the results."""
        for job in list(self._jobs.values()):
            if job.task is not None and not job.task.done():
                job.task.cancel()
        self.results.close()

    async def _run(self, job: Job, message: tuple[Any, ...], request_id: str | None) -> None:
        job.entered = True

        def progress(done: int, total: int) -> None:
            job.state = "running"
            job.done_samples, job.total_samples = done, total

        try:
            status, body = await self.pool.run(message, progress=progress, place=job.place)
            del message
            if status == 200:
                await self._keep(job, body)
            else:
                job.error = json.loads(bytes(body))["error"]
                job.error_status = status
                job.state = "failed"
        except ResultTooLargeError as exc:
            job.error = envelope("LimitExceeded", f"the result ({exc.size / 2**20:.1f} MB) is "
                                 f"larger than job_store_mb = {exc.budget / 2**20:g} "
                                 "(KDQP_JOB_STORE_MB)", limit="job_store_mb")["error"]
            job.error_status, job.state = 413, "failed"
        except ServiceError as exc:
            job.error, job.error_status, job.state = exc.to_dict(), exc.status, "failed"
        except asyncio.CancelledError:
            job.state = "cancelled"
            raise
        except Exception:  # never leave a job running forever
            log.exception("unexpected error in job %s (request_id %s)", job.id, request_id)
            job.error_status, answer = internal_answer(request_id)
            job.error, job.state = answer["error"], "failed"
        finally:
            job.request = None  # a finished job holds nothing of its request in memory
            job.finished_at = time.time()
            job.finished_mono = time.monotonic()

    async def _keep(self, job: Job, body: memoryview) -> None:
        """Store a job's result and request (evicting the oldest results and their jobs)
        and end it."""
        for key in await self.results.put(job.id, body, job.request or b""):
            log.info("job %s evicted: its result made room (KDQP_JOB_STORE_MB)", key)
            self._jobs.pop(key, None)
        job.state = "done"
        job.done_samples = job.total_samples = max(job.total_samples, job.done_samples)
