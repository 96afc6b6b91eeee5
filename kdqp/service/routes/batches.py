"""``/v1/batches``: many plan requests run as one batch (:func:`kdqp.batch`), results
streamed as NDJSON while the batch runs.

* ``POST /v1/batches``: up to ``max_batch`` requests, as a JSON list
  (``Content-Type: application/json``) or NDJSON (``application/x-ndjson``, one request
  per non-blank line); each may carry an ``"id"``. Answers 202 with the batch view
  (``id``, ``state``, ``total``, ``done``, ``counts``). Each request is checked like a
  ``POST /v1/plan`` body (counts, validation, the request limits); a request that fails
  becomes an error result of the batch, never a refusal of the whole batch. The body as
  a whole is held to ``max_body_bytes`` (413), the count to ``max_batch`` (413), the
  unfinished batches to ``max_batches`` (503).
* ``GET /v1/batches/{id}``: the view, with progress.
* ``GET /v1/batches/{id}/results``: NDJSON, one :meth:`kdqp.batch.BatchResult.to_json`
  line per request in completion order, sent as each plan finishes; the stream ends
  when the batch does.
* ``DELETE /v1/batches/{id}``: cancel (running plans are killed).

The plans run in the batch's own worker processes (``batch_workers``, default
``workers``), each within ``plan_timeout_s``, or on a Ray cluster when ``ray_address``
is set (``KDQP_RAY_ADDRESS``; ``local`` starts one in the service). Results are kept in
memory until the batch expires (``job_ttl_s`` after it ends).
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from kdqp.batch import BatchRequest, BatchRun, InvalidRequest, batch, check_id
from kdqp.compile import compile_request
from kdqp.errors import KdqpError
from kdqp.service.admission import check_counts, decode_json, limit_error
from kdqp.service.deps import SettingsDep, require_token
from kdqp.service.errors import ApiError, ServiceError, kdqp_error_answer
from kdqp.service.settings import Settings
from kdqp.service.views import NOT_FOUND, PLAN_ERRORS

BatchState = Literal["running", "done", "failed", "cancelled"]
#: Media types of an NDJSON body.
NDJSON_TYPES = ("application/x-ndjson", "application/ndjson", "application/jsonl",
                "application/x-jsonlines")
#: Interval between two looks for new results of a streamed batch [s].
STREAM_POLL_S = 0.05


class BatchView(BaseModel):
    """State of a batch."""

    id: str
    state: BatchState
    total: int = Field(description="Requests in the batch.")
    done: int = Field(description="Results so far.")
    counts: dict[str, int] = Field(description="Results by status (ok, infeasible, "
                                   "solver_failed, error).")
    executor: str = Field(description="'local' or 'ray'.")
    created_at: float = Field(description="Unix time [s].")
    finished_at: float | None = Field(None, description="Unix time [s].")
    error: dict[str, Any] | None = Field(None, description="Why the batch stopped (failed).")
    results: str = Field(description="URL of the NDJSON results.")


@dataclass
class BatchJob:
    """One batch (server side); results are appended by its thread."""

    id: str
    total: int
    executor: str
    created_at: float = field(default_factory=time.time)
    state: BatchState = "running"
    lines: list[bytes] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    finished_at: float | None = None
    finished_mono: float | None = None
    error: dict[str, Any] | None = None
    run: BatchRun | None = None
    cancelled: bool = False
    thread: threading.Thread | None = field(default=None, repr=False)

    @property
    def finished(self) -> bool:
        """Whether the batch ended."""
        return self.state != "running"

    def view(self) -> dict[str, Any]:
        """The :class:`BatchView` document."""
        return {"id": self.id, "state": self.state, "total": self.total,
                "done": len(self.lines), "counts": dict(self.counts),
                "executor": self.executor, "created_at": self.created_at,
                "finished_at": self.finished_at, "error": self.error,
                "results": f"/v1/batches/{self.id}/results"}

    def cancel(self) -> None:
        """Stop the batch (thread-safe)."""
        self.cancelled = True
        if self.run is not None:
            self.run.cancel()


class BatchStore:
    """Batches by id: at most ``max_batches`` unfinished, finished ones kept ``job_ttl_s``."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._jobs: dict[str, BatchJob] = {}

    def purge(self) -> None:
        """Drop finished batches older than the TTL."""
        now = time.monotonic()
        for key in [k for k, j in self._jobs.items() if j.finished_mono is not None
                    and now - j.finished_mono > self.settings.job_ttl_s]:
            del self._jobs[key]

    def check_room(self) -> None:
        """Refuse a new batch while ``max_batches`` run (503 with Retry-After)."""
        self.purge()
        if sum(not j.finished for j in self._jobs.values()) >= self.settings.max_batches:
            raise ServiceError(f"{self.settings.max_batches} batches are running "
                               "(KDQP_MAX_BATCHES); retry later",
                               retry_after=self.settings.retry_after_s)

    def start(self, items: list[Any]) -> BatchJob:
        """Start a batch of checked items in a thread."""
        self.check_room()
        ray = self.settings.ray_address is not None
        job = BatchJob(uuid.uuid4().hex, len(items), "ray" if ray else "local")
        self._jobs[job.id] = job
        job.thread = threading.Thread(target=self._run, args=(job, items), daemon=True,
                                      name=f"kdqp-batch-{job.id[:8]}")
        job.thread.start()
        return job

    def get(self, batch_id: str) -> BatchJob | None:
        """The batch, or ``None`` when unknown or expired."""
        self.purge()
        return self._jobs.get(batch_id)

    def close(self) -> None:
        """Cancel every batch and wait (bounded) for their threads."""
        for job in self._jobs.values():
            job.cancel()
        for job in self._jobs.values():
            if job.thread is not None:
                job.thread.join(30)

    def _run(self, job: BatchJob, items: list[Any]) -> None:
        s = self.settings
        address = None if s.ray_address in (None, "local") else s.ray_address
        try:
            job.run = batch(items, executor=job.executor,  # type: ignore[arg-type]
                            max_workers=s.batch_workers or s.workers, progress=False,
                            deadline_s=s.plan_timeout_s, address=address)
            if job.cancelled:
                job.run.cancel()
            with job.run:
                for rec in job.run:
                    job.lines.append(rec.to_json() + b"\n")
                    job.counts[rec.status] = job.counts.get(rec.status, 0) + 1
            job.state = "cancelled" if job.cancelled else "done"
        except Exception as exc:  # the executor itself failed (Ray unreachable, ...)
            job.error = (exc.to_dict() if isinstance(exc, KdqpError) else
                         {"type": "InternalError", "message": type(exc).__name__,
                          "field": None})
            job.state = "failed"
        finally:
            job.finished_at = time.time()
            job.finished_mono = time.monotonic()


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Keep the batch store on ``app.state.batches``; cancel the batches at shutdown."""
    store = BatchStore(app.state.service.settings)
    app.state.batches = store
    try:
        yield
    finally:
        await run_in_threadpool(store.close)


router = APIRouter(prefix="/v1/batches", tags=["batch"], dependencies=[Depends(require_token)],
                   lifespan=lifespan)


def _store(request: Request) -> BatchStore:
    store: BatchStore | None = getattr(request.app.state, "batches", None)
    if store is None:  # the app runs without its lifespan (never in the service)
        raise ServiceError("the service is starting", retry_after=1)
    return store


def _unknown() -> ApiError:
    return ApiError(404, "NotFound", "unknown or expired batch", field="batch_id")


async def _read(request: Request, settings: Settings) -> tuple[bytes, bool]:
    """The body (held to ``max_body_bytes``) and whether it is NDJSON."""
    media = (request.headers.get("content-type") or "").split(";", 1)[0].strip().lower()
    ndjson = media in NDJSON_TYPES
    if not ndjson and media != "application/json":
        raise ApiError(415, "UnsupportedMediaType", "a batch is a JSON list "
                       "(application/json) or NDJSON (application/x-ndjson)")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > settings.max_body_bytes:
            raise limit_error("body", "bytes (at least)", len(body), "max_body_bytes", settings)
    return bytes(body), ndjson


def _documents(body: bytes, ndjson: bool, settings: Settings) -> list[Any]:
    """The batch's documents; an NDJSON line that is not JSON becomes an InvalidRequest."""
    if not ndjson:
        docs = decode_json(body)
        if not isinstance(docs, list):
            raise ApiError(422, "RequestError", "a batch is a JSON list of requests",
                           field="request")
    else:
        docs = []
        for number, line in enumerate(body.split(b"\n"), start=1):
            if not line.strip():
                continue
            try:
                docs.append(decode_json(line))
            except ApiError as exc:
                docs.append(InvalidRequest(exc.to_dict() | {"message": f"line {number}: "
                                                            f"{exc.message}"}))
            if len(docs) > settings.max_batch:
                break
    if len(docs) > settings.max_batch:
        raise limit_error("request", "requests (at least)" if ndjson else "requests",
                          len(docs), "max_batch", settings)
    if not docs:
        raise ApiError(422, "RequestError", "the batch has no request", field="request")
    return docs


def _check(doc: Any, settings: Settings) -> Any:
    """A compiled :class:`~kdqp.batch.BatchRequest`, or an InvalidRequest with the error
    ``POST /v1/plan`` would have answered."""
    if isinstance(doc, InvalidRequest):
        return doc
    rid, error = check_id(doc.get("id")) if isinstance(doc, dict) else (None, None)
    if error is not None:
        return InvalidRequest(error)
    try:
        if isinstance(doc, dict):
            doc = {k: v for k, v in doc.items() if k != "id"}
        check_counts(doc, settings)
        return BatchRequest(compile_request(doc, limits=settings.request_limits()), rid)
    except KdqpError as exc:
        return InvalidRequest(kdqp_error_answer(exc)[1]["error"], rid)


def _checked(body: bytes, ndjson: bool, settings: Settings) -> list[Any]:
    return [_check(doc, settings) for doc in _documents(body, ndjson, settings)]


@router.post("", status_code=202, response_model=BatchView, responses=PLAN_ERRORS)
async def create_batch(request: Request, settings: SettingsDep) -> Response:
    """Start a batch; follow it with ``GET /v1/batches/{id}`` and ``.../results``."""
    store = _store(request)
    store.check_room()
    body, ndjson = await _read(request, settings)
    items = await run_in_threadpool(_checked, body, ndjson, settings)
    job = store.start(items)
    return _json(job.view(), 202, {"Location": f"/v1/batches/{job.id}"})


@router.get("/{batch_id}", response_model=BatchView, responses=NOT_FOUND)
async def get_batch(batch_id: str, request: Request) -> Response:
    """State and progress of a batch."""
    job = _store(request).get(batch_id)
    if job is None:
        raise _unknown()
    return _json(job.view())


@router.get("/{batch_id}/results", responses=NOT_FOUND,
            response_class=StreamingResponse)
async def batch_results(batch_id: str, request: Request) -> StreamingResponse:
    """NDJSON results, streamed as the plans finish (one line per request)."""
    job = _store(request).get(batch_id)
    if job is None:
        raise _unknown()
    # X-Accel-Buffering: a reverse proxy (nginx) passes each line on as it comes
    return StreamingResponse(_stream(job), media_type="application/x-ndjson",
                             headers={"X-Accel-Buffering": "no", "Cache-Control": "no-cache"})


@router.delete("/{batch_id}", response_model=BatchView, responses=NOT_FOUND)
async def cancel_batch(batch_id: str, request: Request) -> Response:
    """Cancel a batch: queued requests are dropped, running plans killed."""
    job = _store(request).get(batch_id)
    if job is None:
        raise _unknown()
    job.cancel()
    for _ in range(200):  # the batch's thread notices within ≈ 0.2 s
        if job.finished:
            break
        await asyncio.sleep(0.05)
    return _json(job.view())


async def _stream(job: BatchJob) -> AsyncIterator[bytes]:
    sent = 0
    while True:
        finished = job.finished  # read before the lines: none is missed at the end
        count = len(job.lines)
        if count > sent:
            yield b"".join(job.lines[sent:count])
            sent = count
        elif finished:
            return
        else:
            await asyncio.sleep(STREAM_POLL_S)


def _json(doc: dict[str, Any], status: int = 200,
          headers: dict[str, str] | None = None) -> Response:
    return Response(json.dumps(doc), status_code=status, media_type="application/json",
                    headers=headers)


__all__ = ["BatchStore", "BatchView", "lifespan", "router"]
