"""The ``"ray"`` executor of :func:`kdqp.batch`: one Ray task per chunk of requests.

Requests are grouped into chunks of about ``chunk_s`` of estimated work
(:func:`kdqp.batch.estimate_cost`: samples × robots), so that Ray's per-task overhead
(scheduling, argument and result transfer: about a millisecond) is paid once per
chunk, not once per plan. A task returns one ``bytes`` object, never pickled Python
objects: for each request a JSON head ``[status, elapsed_s, length]``, a newline, then
``length`` bytes of result or error JSON. At most :data:`INFLIGHT_PER_CPU` chunks per
cluster CPU are in flight, which bounds the object store's share of arguments and
results whatever the batch size.

A task whose worker dies is retried by Ray (``max_retries``); after the last attempt
every request of its chunk is reported as ``WorkerCrashed``. Deadlines are checked in
the worker between samples (every 25 steps). Closing the run cancels the outstanding
tasks.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import threading
import time
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from kdqp.batch import (
    BatchResult,
    Item,
    Reducer,
    decode,
    error_record,
    failed,
    plan_payload,
)
from kdqp.errors import KdqpError

#: Chunks in flight per cluster CPU.
INFLIGHT_PER_CPU = 4
#: Most requests in one chunk.
MAX_CHUNK = 1000
#: Longest wait between two checks of cancellation [s].
POLL_S = 0.2
INSTALL_HINT = 'pip install "kdqp[ray]"'


@dataclass(frozen=True)
class RayOptions:
    """Ray settings of a batch (see :func:`kdqp.batch.batch`)."""

    address: str | None = None
    num_cpus: int | None = None
    deadline_s: float | None = None
    max_retries: int = 1
    chunk_size: int | None = None
    chunk_s: float = 0.1
    reduce: Reducer | None = None


def import_ray() -> Any:
    """The ``ray`` module.

    Raises:
        KdqpError: Ray is not installed (the message says how to install it).
    """
    try:
        import ray
    except ImportError:
        raise KdqpError(f'executor="ray" needs Ray, an optional extra: {INSTALL_HINT}',
                        field="executor") from None
    return ray


def plan_chunk(payloads: list[Any], deadline_s: float | None,
               reduce: Reducer | None = None) -> bytes:
    """Body of a Ray task: plan each request of a chunk (see the module docstring)."""
    out = bytearray()
    for payload in payloads:
        tic = time.perf_counter()
        status, body = plan_payload(payload, deadline_s, reduce)
        out += json.dumps([status, time.perf_counter() - tic, len(body)]).encode() + b"\n"
        out += body
    return bytes(out)


def split_chunk(blob: bytes) -> Iterator[tuple[str, float, bytes]]:
    """The ``(status, elapsed_s, body)`` records of a :func:`plan_chunk` answer."""
    view = memoryview(blob)
    pos = 0
    while pos < len(blob):
        end = blob.index(b"\n", pos)
        status, elapsed, length = json.loads(blob[pos:end])
        pos = end + 1 + int(length)
        yield status, float(elapsed), bytes(view[end + 1:pos])


def chunks(items: Iterable[Item], size: int | None, chunk_s: float,
           cap: int) -> Iterator[list[Item]]:
    """Group items: ``size`` each, or up to ``chunk_s`` of estimated work (≤ ``cap``)."""
    group: list[Item] = []
    cost = 0.0
    for item in items:
        group.append(item)
        cost += item.cost_s
        full = len(group) >= size if size is not None else (cost >= chunk_s
                                                             or len(group) >= cap)
        if full:
            yield group
            group, cost = [], 0.0
    if group:
        yield group


@functools.lru_cache(maxsize=1)
def _remote(ray: Any) -> Any:
    return ray.remote(num_cpus=1)(plan_chunk)


def _init(ray: Any, options: RayOptions) -> None:
    if ray.is_initialized():
        return
    try:
        if options.address is not None:
            ray.init(address=options.address)
        else:
            ray.init(num_cpus=options.num_cpus, include_dashboard=False)
    except Exception as exc:  # unreachable cluster, bad address, ...
        where = f"the Ray cluster at {options.address[:100]!r}" if options.address else "Ray"
        raise KdqpError(f"cannot start or join {where}: {type(exc).__name__}: "
                        f"{str(exc)[:200]}", field="address") from None


def _results(ray: Any, ref: Any, chunk: list[Item], retries: int,
             reduced: bool) -> Iterator[BatchResult]:
    try:
        blob = ray.get(ref)
    except ray.exceptions.RayTaskError as exc:  # an exception inside plan_chunk: a bug
        for item in chunk:
            yield failed(item, error_record("PlanError", f"the Ray task failed: "
                                            f"{type(exc.cause).__name__}"[:300]))
        return
    except ray.exceptions.RayError as exc:  # worker or node died, object lost, ...
        for item in chunk:
            item.attempts = retries + 1
            yield failed(item, error_record(
                "WorkerCrashed", f"the Ray task failed after {retries + 1} attempt(s): "
                f"{type(exc).__name__}"))
        return
    records = list(split_chunk(blob))
    if len(records) != len(chunk):  # pragma: no cover - plan_chunk answers every payload
        raise KdqpError(f"a Ray task answered {len(records)} of {len(chunk)} requests")
    for item, (status, elapsed, body) in zip(chunk, records, strict=True):
        yield decode(item, status, body, elapsed, reduced)


class _Submitter:
    """Chunks in flight on the cluster."""

    def __init__(self, ray: Any, options: RayOptions, source: Iterator[list[Item]],
                 limit: int) -> None:
        self.ray = ray
        self.task = _remote(ray).options(max_retries=options.max_retries)
        self.options = options
        self.source = source
        self.limit = limit
        self.inflight: dict[Any, list[Item]] = {}
        self.exhausted = False

    def submit(self) -> Iterator[BatchResult]:
        """Top up the chunks in flight; yield the requests that failed before planning."""
        while not self.exhausted and len(self.inflight) < self.limit:
            chunk = next(self.source, None)
            if chunk is None:
                self.exhausted = True
                return
            for item in chunk:
                if item.error is not None:
                    yield failed(item, item.error)
            chunk = [item for item in chunk if item.error is None]
            if chunk:
                for item in chunk:
                    item.attempts = 1
                ref = self.task.remote([item.payload for item in chunk],
                                       self.options.deadline_s, self.options.reduce)
                self.inflight[ref] = chunk

    def collect(self) -> Iterator[BatchResult]:
        """Yield the results of every finished chunk (waiting up to :data:`POLL_S`)."""
        refs = list(self.inflight)
        done, rest = self.ray.wait(refs, num_returns=1, timeout=POLL_S)
        if done and rest:
            more, _ = self.ray.wait(rest, num_returns=len(rest), timeout=0)
            done += more
        for ref in done:
            yield from _results(self.ray, ref, self.inflight.pop(ref), self.options.max_retries,
                                self.options.reduce is not None)

    def cancel(self) -> None:
        """Cancel every chunk in flight."""
        for ref in self.inflight:
            with contextlib.suppress(Exception):
                self.ray.cancel(ref)
        self.inflight.clear()


def run_ray(items: Iterable[Item], cancel: threading.Event, options: RayOptions, *,
            total: int | None) -> Generator[BatchResult, None, None]:
    """Run a batch as Ray tasks (see :func:`kdqp.batch.batch`)."""
    ray = import_ray()
    _init(ray, options)
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    cap = MAX_CHUNK if total is None else max(1, min(MAX_CHUNK, math.ceil(total / cpus)))
    sub = _Submitter(ray, options, chunks(items, options.chunk_size, options.chunk_s, cap),
                     INFLIGHT_PER_CPU * cpus)
    try:
        while not cancel.is_set():
            yield from sub.submit()
            if not sub.inflight:
                if sub.exhausted:
                    return
                continue
            yield from sub.collect()
    finally:
        sub.cancel()
