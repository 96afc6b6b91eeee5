"""The client's retries on 503 with Retry-After, and its progress bar (httpx MockTransport)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, ClassVar

import httpx
import pytest

from kdqp import client as client_module
from kdqp.client import AsyncClient, Client, ServiceUnavailableError

OVERLOADED = {"error": {"type": "Overloaded", "message": "queue full", "field": None}}


def flaky(busy: int, ok: dict[str, Any], seen: list[httpx.Request],
          retry_after: str | None = "2") -> Callable[[httpx.Request], httpx.Response]:
    """A service that answers 503 ``busy`` times, then ``ok``."""

    def handle(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if len(seen) <= busy:
            headers = {} if retry_after is None else {"Retry-After": retry_after}
            return httpx.Response(503, json=OVERLOADED, headers=headers)
        return httpx.Response(200, json=ok)

    return handle


def test_a_503_is_retried_after_retry_after(monkeypatch: pytest.MonkeyPatch) -> None:
    waits: list[float] = []
    monkeypatch.setattr(client_module.time, "sleep", waits.append)
    seen: list[httpx.Request] = []
    with Client(transport=httpx.MockTransport(flaky(2, {"status": "ok"}, seen))) as c:
        assert c.health() == {"status": "ok"}
    assert len(seen) == 3 and waits == [2.0, 2.0]


def test_retries_are_bounded_and_configurable(monkeypatch: pytest.MonkeyPatch) -> None:
    waits: list[float] = []
    monkeypatch.setattr(client_module.time, "sleep", waits.append)
    seen: list[httpx.Request] = []
    transport = httpx.MockTransport(flaky(10, {}, seen))
    with Client(transport=transport, retries=2) as c, pytest.raises(
            ServiceUnavailableError) as info:
        c.health()
    assert info.value.retry_after == 2.0 and len(seen) == 3
    seen.clear()
    transport = httpx.MockTransport(flaky(10, {}, seen))
    with Client(transport=transport, retries=0) as c, pytest.raises(ServiceUnavailableError):
        c.robots()
    assert len(seen) == 1


def test_a_503_without_retry_after_is_not_retried(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(client_module.time, "sleep", lambda s: None)
    seen: list[httpx.Request] = []
    transport = httpx.MockTransport(flaky(1, {}, seen, retry_after=None))
    with Client(transport=transport) as c, pytest.raises(ServiceUnavailableError):
        c.info()
    assert len(seen) == 1


def test_the_wait_is_capped(monkeypatch: pytest.MonkeyPatch) -> None:
    waits: list[float] = []
    monkeypatch.setattr(client_module.time, "sleep", waits.append)
    seen: list[httpx.Request] = []
    with Client(transport=httpx.MockTransport(flaky(1, {}, seen, "3600"))) as c:
        c.info()
    assert waits == [client_module.MAX_RETRY_WAIT]


def test_the_async_client_retries_plans(monkeypatch: pytest.MonkeyPatch) -> None:
    waits: list[float] = []

    async def nap(seconds: float) -> None:
        waits.append(seconds)

    monkeypatch.setattr(client_module.asyncio, "sleep", nap)
    seen: list[httpx.Request] = []

    async def go() -> str:
        async with AsyncClient(transport=httpx.MockTransport(
                flaky(1, {"id": "j1"}, seen, "1"))) as c:
            return await c.submit({"dt": 0.1})

    assert asyncio.run(go()) == "j1"
    assert [r.method for r in seen] == ["POST", "POST"] and waits == [1.0]
    assert seen[0].content == seen[1].content  # the same plan, sent again


def jobs(states: list[tuple[int, str]]) -> Callable[[httpx.Request], httpx.Response]:
    """A job that reports ``(done_samples, state)`` on successive polls (total 400)."""
    polls = iter(states)

    def handle(_request: httpx.Request) -> httpx.Response:
        done, state = next(polls)
        body = {"id": "j", "state": state, "done_samples": done, "total_samples": 400,
                "result": None, "error": {"type": "Cancelled", "message": "cancelled"}}
        return httpx.Response(200, json=body)

    return handle


class FakeBar:
    made: ClassVar[list[FakeBar]] = []

    def __init__(self, *, total: int, unit: str, **_: Any) -> None:
        self.total, self.unit, self.n, self.closed = total, unit, 0, False
        FakeBar.made.append(self)

    def update(self, k: int) -> None:
        self.n += k

    def close(self) -> None:
        self.closed = True


def _wait(progress: bool, monkeypatch: pytest.MonkeyPatch) -> list[FakeBar]:
    import tqdm

    FakeBar.made = []
    monkeypatch.setattr(tqdm, "tqdm", FakeBar)
    monkeypatch.setattr(client_module.time, "sleep", lambda s: None)
    transport = httpx.MockTransport(jobs([(0, "running"), (150, "running"),
                                          (400, "cancelled")]))
    with Client(transport=transport) as c, pytest.raises(client_module.RemoteError):
        c.wait("j", progress=progress, poll_interval=0.0)
    return FakeBar.made


def test_wait_without_progress_draws_no_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    assert _wait(False, monkeypatch) == []


def test_the_bar_counts_samples(monkeypatch: pytest.MonkeyPatch) -> None:
    bars = _wait(True, monkeypatch)
    assert len(bars) == 1
    bar = bars[0]
    assert bar.unit == "sample" and bar.total == 400 and bar.n == 400 and bar.closed
