"""Batch planning: many requests planned in parallel, results streamed as they finish.

::

    for rec in kdqp.batch(requests, executor="local", max_workers=2, deadline_s=30):
        print(rec.index, rec.id, rec.status, rec.error)

``requests`` is any iterable (a list, or a generator for studies too big to hold) of
request dicts or :class:`~kdqp.schemas.PlanRequest` objects. A dict may carry an
``"id"`` (a string or an integer): :class:`~kdqp.schemas.PlanRequest` has no such field,
so it is taken out of the dict before the request is validated and comes back on the
result. Every request gives exactly one :class:`BatchResult`, in completion order (or in
input order with ``ordered=True``): the plan result's JSON bytes, or an error record
``{"type", "message", "field"}``. A request that cannot carry an id (a ``PlanRequest``, or
a :class:`~kdqp.compile.PlanProblem` compiled beforehand with the caller's limits) comes
wrapped in a :class:`BatchRequest`. An invalid request, a failed plan, a plan past its
deadline or a worker that died never aborts the batch.

Executors:

* ``"local"`` (:mod:`kdqp.batch_local`): worker processes on this machine, fresh
  interpreters; a plan past ``deadline_s`` has its worker killed and replaced.
* ``"ray"`` (:mod:`kdqp.batch_ray`): Ray tasks on a cluster (``address``) or a local
  one, one task per chunk of about ``chunk_s`` of estimated work; needs
  ``pip install "kdqp[ray]"``.

With ``reduce``, a function runs in the worker on each plan and only its JSON value
comes back (for studies of many plans that keep a few numbers of each).

Results are planned by :func:`kdqp.plan` in the worker and equal the in-process result
bit for bit except the wall-clock fields :data:`TIMING_FIELDS` of ``diagnostics``
(compare with :func:`strip_timing`).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

from kdqp.errors import KdqpError

#: Wall-clock fields of ``PlanResult.diagnostics``: they differ from run to run; every
#: other byte of a result is reproducible.
TIMING_FIELDS = ("plan_time_s", "solve_time_s", "step_time_s", "step_solve_time_s",
                 "setup_time_s")

#: Estimated planning cost of one sample of one robot [s] (paper plan: 35 ms for
#: 630 samples × 2 robots on this project's 2-core machine; see examples/bench_batch.py).
SAMPLE_COST_S = 2.8e-5
#: Cost factor of a request with collision geometry (pillar scene: 71 ms vs 35 ms).
COLLISION_FACTOR = 2.0
#: Longest accepted request id (characters).
MAX_ID_LENGTH = 200

Status = Literal["ok", "relaxed", "infeasible", "solver_failed", "error"]
RequestId = str | int | None
#: A reduction run in the worker on each plan: ``(request, PlanResult) -> JSON value``.
Reducer = Callable[[Any, Any], Any]


@dataclass(frozen=True)
class BatchResult:
    """The outcome of one request of a batch.

    Attributes:
        index: Position of the request in the input (0-based).
        id: The request's ``"id"``, or ``None``.
        status: The plan's status (``"ok"``, ``"relaxed"``, ``"infeasible"``,
            ``"solver_failed"``), or
            ``"error"`` when no plan result exists (then see ``error``).
        body: The :class:`~kdqp.schemas.PlanResult` JSON bytes, or ``None``.
        error: ``{"type", "message", "field"}`` when ``status`` is ``"error"``: a
            :class:`~kdqp.errors.KdqpError` of the request (``RequestError``, ...),
            ``PlanTimeout``, ``WorkerCrashed`` or ``PlanError`` (unexpected failure).
        attempts: How many times the request was started (> 1 after a worker died).
        elapsed_s: Wall time of the plan in its worker [s] (chunk share on Ray).
        reduced: ``body`` is the JSON of the batch's ``reduce`` value, not a result.
    """

    index: int
    id: RequestId
    status: Status
    body: bytes | None = None
    error: dict[str, Any] | None = None
    attempts: int = 1
    elapsed_s: float = 0.0
    reduced: bool = False

    @property
    def ok(self) -> bool:
        """Whether the plan ended with status ``"ok"``."""
        return self.status == "ok"

    def result(self) -> Any:
        """The :class:`~kdqp.schemas.PlanResult` (parsed from :attr:`body`).

        Raises:
            KdqpError: the request has no result (``status == "error"``).
        """
        if self.body is None or self.reduced:
            err = self.error or {"type": "reduced", "message": "the batch kept what its "
                                 "reduce function returned: see value()"}
            raise KdqpError(f"request {self.index} has no result: {err.get('type')}: "
                            f"{err.get('message')}", field=err.get("field"))
        from kdqp.schemas import PlanResult

        return PlanResult.model_validate_json(self.body)

    def value(self) -> Any:
        """The parsed :attr:`body`: the ``reduce`` value, or the result document (a dict);
        ``None`` without a body."""
        return None if self.body is None else json.loads(self.body)

    def to_json(self) -> bytes:
        """One NDJSON line (without the newline): ``{"index", "id", "status", "attempts",
        "elapsed_s", "error", "result"}``, the result (or the ``reduce`` value) spliced in
        without re-encoding."""
        head = json.dumps({"index": self.index, "id": self.id, "status": self.status,
                           "attempts": self.attempts, "elapsed_s": round(self.elapsed_s, 6),
                           "error": self.error}).encode()
        return head[:-1] + b', "result": ' + (self.body or b"null") + b"}"


@dataclass
class Item:
    """One request on its way to a worker (internal)."""

    index: int
    id: RequestId
    payload: Any
    error: dict[str, Any] | None = None
    attempts: int = 0
    cost_s: float = field(default=0.0)


def error_record(kind: str, message: str, field: str | None = None) -> dict[str, Any]:
    """An error record ``{"type", "message", "field"}``."""
    return {"type": kind, "message": message, "field": field}


def strip_timing(body: bytes | str | dict[str, Any]) -> dict[str, Any]:
    """A result document without the wall-clock fields :data:`TIMING_FIELDS`.

    Args:
        body: A :class:`~kdqp.schemas.PlanResult` as JSON bytes, text or dict.

    Returns:
        The parsed document with ``diagnostics`` minus the timing fields.
    """
    doc = dict(body) if isinstance(body, dict) else json.loads(body)
    doc["diagnostics"] = {k: v for k, v in doc.get("diagnostics", {}).items()
                          if k not in TIMING_FIELDS}
    return doc


def _problem(payload: Any) -> Any:
    """``payload`` if it is a compiled :class:`~kdqp.compile.PlanProblem`, else ``None``."""
    if isinstance(payload, dict | list | str | int | float) or payload is None:
        return None
    from kdqp.compile import PlanProblem

    return payload if isinstance(payload, PlanProblem) else None


def estimate_cost(payload: Any) -> float:
    """Rough planning time of a request [s]: samples × robots × :data:`SAMPLE_COST_S`.

    Reads the raw document without validating it; an unreadable one costs nothing (it
    fails fast in the worker).
    """
    problem = _problem(payload)
    if problem is not None:
        factor = COLLISION_FACTOR if problem.scene is not None else 1.0
        return float(problem.sample_count * len(problem.system.robots) * SAMPLE_COST_S * factor)
    try:
        doc = payload if isinstance(payload, dict) else payload.model_dump()
        task = doc["task"]
        times = ([task["trajectory"]["times"]] if task.get("kind") == "carry"
                 else [t["trajectory"]["times"] for t in task["tools"]])
        start = min(float(t[0]) for t in times)
        end = max(float(t[-1]) for t in times)
        samples = (end - start) / float(doc.get("dt", 0.01)) + 1.0
        robots = len(doc["robots"])
        geometry = bool(doc.get("obstacles")) or any(r.get("links") for r in doc["robots"])
    except Exception:  # any malformed document: the worker reports it
        return 0.0
    if not math.isfinite(samples) or samples < 0:
        return 0.0
    return min(samples, 1e9) * robots * SAMPLE_COST_S * (COLLISION_FACTOR if geometry else 1.0)


@dataclass(frozen=True)
class InvalidRequest:
    """A placeholder for a request that failed before the batch (an NDJSON line that is
    not JSON, ...): it is not planned and comes back as an error result.

    Attributes:
        error: The error record ``{"type", "message", "field"}`` to report.
        id: The request id to report, if known.
    """

    error: dict[str, Any]
    id: RequestId = None


@dataclass(frozen=True)
class BatchRequest:
    """A request with its id, for requests that cannot carry one (a
    :class:`~kdqp.schemas.PlanRequest`, a compiled :class:`~kdqp.compile.PlanProblem`).

    Attributes:
        request: The request dict, ``PlanRequest`` or ``PlanProblem``.
        id: Its id (a string or an integer), or ``None``.
    """

    request: Any
    id: RequestId = None


def check_id(value: Any) -> tuple[RequestId, dict[str, Any] | None]:
    """``(id, None)`` for a valid request id, ``(None, error record)`` otherwise."""
    if value is None or (isinstance(value, str | int) and not isinstance(value, bool)
                         and not (isinstance(value, str) and len(value) > MAX_ID_LENGTH)):
        return value, None
    return None, error_record("RequestError", f"id: must be a string of at most "
                              f"{MAX_ID_LENGTH} characters or an integer", "id")


def make_items(requests: Iterable[Any]) -> Iterator[Item]:
    """Number the requests and take each dict's ``"id"`` out (lazily)."""
    for index, request in enumerate(requests):
        if isinstance(request, InvalidRequest):
            yield Item(index, request.id, None, dict(request.error))
            continue
        payload, rid, error = request, None, None
        if isinstance(request, BatchRequest):
            payload = request.request
            rid, error = check_id(request.id)
        elif isinstance(request, dict) and "id" in request:
            payload = {k: v for k, v in request.items() if k != "id"}
            rid, error = check_id(request["id"])
        yield Item(index, rid, payload, error, cost_s=estimate_cost(payload))


class DeadlineExceededError(Exception):
    """Raised inside a plan run past its deadline (Ray workers; internal)."""


def plan_payload(payload: Any, deadline_s: float | None = None,
                 reduce: Reducer | None = None) -> tuple[Status, bytes]:
    """Plan one request in a worker: ``(status, body)``.

    ``body`` is the :class:`~kdqp.schemas.PlanResult` JSON (with ``reduce``: the JSON of
    ``reduce(payload, result)``), or, with status ``"error"``, the JSON error record.
    With ``deadline_s`` the plan is stopped between samples once it runs longer (a
    ``PlanTimeout`` error).
    """
    from kdqp.api import plan, run_problem

    check = None
    if deadline_s is not None:
        stop = time.monotonic() + deadline_s

        def check(_done: int, _total: int) -> None:
            if time.monotonic() > stop:
                raise DeadlineExceededError

    try:
        problem = _problem(payload)
        result = (plan(payload, progress=check) if problem is None
                  else run_problem(problem, progress=check))
        if reduce is not None:
            return result.status, json.dumps(reduce(payload, result)).encode()
        return result.status, type(result).__pydantic_serializer__.to_json(result)
    except DeadlineExceededError:
        err = timeout_record(deadline_s or 0.0)
    except KdqpError as exc:
        err = exc.to_dict()
    except Exception as exc:  # a bug or an input the core did not foresee
        err = error_record("PlanError", f"{type(exc).__name__}: {exc}"[:300])
    return "error", json.dumps(err).encode()


def timeout_record(deadline_s: float) -> dict[str, Any]:
    """Error record of a plan stopped at its deadline."""
    return error_record("PlanTimeout", f"the plan ran past its deadline of {deadline_s:g} s")


def decode(item: Item, status: str, body: bytes, elapsed: float,
           reduced: bool = False) -> BatchResult:
    """The :class:`BatchResult` of a worker's answer ``(status, body)``."""
    if status == "error":
        return BatchResult(item.index, item.id, "error", None, json.loads(body),
                           item.attempts, elapsed)
    return BatchResult(item.index, item.id, status, body, None,  # type: ignore[arg-type]
                       item.attempts, elapsed, reduced)


def failed(item: Item, error: dict[str, Any], elapsed: float = 0.0) -> BatchResult:
    """The error :class:`BatchResult` of an item."""
    return BatchResult(item.index, item.id, "error", None, error, max(item.attempts, 1),
                       elapsed)


class BatchRun:
    """The iterator :func:`batch` returns: results as they finish.

    Closing it (``close()``, leaving a ``with`` block, or a ``KeyboardInterrupt`` while
    iterating) stops the outstanding work: queued requests are dropped and running plans
    killed. :meth:`cancel` may be called from another thread.

    Attributes:
        total: Number of requests when the input has a length, else ``None``.
        done: Results delivered so far.
        counts: Results by status.
    """

    def __init__(self, source: Callable[[threading.Event], Generator[BatchResult, None, None]],
                 total: int | None, progress: bool, ordered: bool) -> None:
        self.total = total
        self.done = 0
        self.counts: dict[str, int] = {}
        self._cancel = threading.Event()
        self._gen = source(self._cancel)
        self._ordered = ordered
        self._buffer: dict[int, BatchResult] = {}
        self._next = 0
        self._bar: Any = _bar(total) if progress else None

    def __iter__(self) -> BatchRun:
        return self

    def __next__(self) -> BatchResult:
        try:
            rec = self._pull()
        except BaseException:
            self.close()
            raise
        self.done += 1
        self.counts[rec.status] = self.counts.get(rec.status, 0) + 1
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str(", ".join(f"{k} {v}" for k, v in self.counts.items()),
                                      refresh=False)
        return rec

    def _pull(self) -> BatchResult:
        if not self._ordered:
            return next(self._gen)
        while self._next not in self._buffer:
            rec = next(self._gen, None)
            if rec is None:
                if self._buffer:  # pragma: no cover - every index is delivered once
                    raise KdqpError(f"batch lost results before index {min(self._buffer)}")
                raise StopIteration
            self._buffer[rec.index] = rec
        self._next += 1
        return self._buffer.pop(self._next - 1)

    def cancel(self) -> None:
        """Ask the run to stop (thread-safe); iteration ends within about 0.2 s."""
        self._cancel.set()

    def close(self) -> None:
        """Stop the outstanding work and release the workers."""
        self._cancel.set()
        self._gen.close()
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> BatchRun:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _bar(total: int | None) -> Any:
    try:
        from tqdm import tqdm
    except ImportError:  # the bar is a convenience: no tqdm, no bar
        return None
    return tqdm(total=total, unit="plan", desc="kdqp batch", leave=False)


def _check_arguments(deadline_s: float | None, max_workers: int | None, max_retries: int,
                     reduce: Reducer | None) -> None:
    if deadline_s is not None and not deadline_s > 0:
        raise KdqpError("deadline_s must be positive", field="deadline_s")
    if max_workers is not None and max_workers < 1:
        raise KdqpError("max_workers must be at least 1", field="max_workers")
    if max_retries < 0:
        raise KdqpError("max_retries must not be negative", field="max_retries")
    if reduce is not None:
        import pickle

        try:
            pickle.dumps(reduce)
        except Exception:
            raise KdqpError("reduce must be picklable: a module-level function or a "
                            "functools.partial of one", field="reduce") from None


def batch(requests: Iterable[Any], *, executor: Literal["local", "ray"] = "local",
          max_workers: int | None = None, progress: bool = True,
          deadline_s: float | None = None, address: str | None = None,
          ordered: bool = False, max_retries: int = 1, chunk_size: int | None = None,
          chunk_s: float = 0.1, reduce: Reducer | None = None) -> BatchRun:
    """Plan many requests in parallel; iterate over the results as they finish.

    Args:
        requests: Request dicts (each may carry an ``"id"``),
            :class:`~kdqp.schemas.PlanRequest` or :class:`~kdqp.compile.PlanProblem`
            objects, :class:`BatchRequest` (a request and its id) or
            :class:`InvalidRequest` (reported as is); any iterable, read lazily.
        executor: ``"local"`` (worker processes here) or ``"ray"`` (Ray tasks).
        max_workers: Local: worker processes (default: the usable CPUs). Ray: CPUs of
            the local cluster started when none runs and no ``address`` is given.
        progress: Show a tqdm bar on stderr.
        deadline_s: Wall-time limit of each plan [s] (``None``: none). Local: the
            worker is killed and replaced; Ray: the plan stops at its next sample check.
        address: Ray cluster address (``"auto"``, ``"ray://host:10001"``); ``None``
            joins the running one or starts a local cluster.
        ordered: Deliver in input order instead of completion order.
        max_retries: How often a request whose worker died is started again before it
            is reported as ``WorkerCrashed``.
        chunk_size: Ray: requests per task (default: about ``chunk_s`` of estimated work).
        chunk_s: Ray: estimated work per task [s].
        reduce: Run in the worker on every plan result, ``reduce(request, result)``; its
            JSON-compatible return value travels back instead of the result (``body``;
            :meth:`BatchResult.value`). A picklable callable: a module-level function or
            a :func:`functools.partial` of one.

    Returns:
        A :class:`BatchRun`: an iterator of :class:`BatchResult`, one per request.

    Raises:
        KdqpError: ``executor="ray"`` without Ray installed, or an invalid argument.
    """
    _check_arguments(deadline_s, max_workers, max_retries, reduce)
    total = len(requests) if hasattr(requests, "__len__") else None  # type: ignore[arg-type]
    items = make_items(requests)
    if executor == "local":
        from kdqp.batch_local import run_local

        def source(cancel: threading.Event) -> Generator[BatchResult, None, None]:
            return run_local(items, cancel, workers=max_workers, deadline_s=deadline_s,
                             max_retries=max_retries, total=total, reduce=reduce)
    elif executor == "ray":
        from kdqp.batch_ray import RayOptions, import_ray, run_ray

        import_ray()  # fail here, not on the first next()
        options = RayOptions(address, max_workers, deadline_s, max_retries, chunk_size, chunk_s,
                             reduce)

        def source(cancel: threading.Event) -> Generator[BatchResult, None, None]:
            return run_ray(items, cancel, options, total=total)
    else:
        raise KdqpError(f"executor must be 'local' or 'ray', not {str(executor)[:40]!r}",
                        field="executor")
    return BatchRun(source, total, progress, ordered)


__all__ = ["TIMING_FIELDS", "BatchRequest", "BatchResult", "BatchRun", "InvalidRequest", "batch",
           "estimate_cost", "strip_timing"]
