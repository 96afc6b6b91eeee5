"""The jobs' result store: disk, byte budget, oldest-first eviction, chunked downloads."""

from __future__ import annotations

import asyncio
import os
import tempfile

import pytest

from kdqp.service import results
from kdqp.service.results import ResultStore, ResultTooLargeError


async def _download(store: ResultStore, key: str) -> bytes:
    reader = store.reader(key)
    assert reader is not None
    return b"".join([chunk async for chunk in reader.chunks()])


def test_budget_and_oldest_first_eviction() -> None:
    async def go() -> None:
        store = ResultStore(budget=100)
        assert await store.put("a", b"a" * 40) == []
        assert await store.put("b", b"b" * 40) == []
        assert store.used == 80
        assert await store.put("c", b"c" * 50) == ["a"]  # the oldest goes first
        assert "a" not in store and store.read("a") is None and store.reader("a") is None
        assert store.used == 90 and len(store) == 2
        assert await store.put("d", b"d" * 100) == ["b", "c"]
        assert store.read("d") == b"d" * 100 and store.used == 100
        with pytest.raises(ResultTooLargeError) as info:
            await store.put("e", b"e" * 101)
        assert info.value.size == 101 and info.value.budget == 100
        assert store.read("d") == b"d" * 100  # a refusal evicts nothing
        store.discard("d")
        store.discard("d")
        assert store.used == 0 and len(store) == 0

    asyncio.run(go())


def test_downloads_are_chunked_concurrent_and_survive_eviction(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(results, "CHUNK_BYTES", 1000)
    body = bytes(range(256)) * 40  # 10240 bytes: 11 chunks

    async def go() -> None:
        store = ResultStore(budget=20_000)
        await store.put("r", body)
        reader = store.reader("r")
        assert reader is not None and reader.size == len(body)
        sizes = [len(chunk) async for chunk in reader.chunks()]
        assert sizes == [1000] * 10 + [240]
        many = await asyncio.gather(*(_download(store, "r") for _ in range(8)))
        assert all(m == body for m in many)
        late = store.reader("r")
        assert late is not None
        store.discard("r")  # evicted while a download is under way
        assert b"".join([c async for c in late.chunks()]) == body
        assert store.reader("r") is None

    asyncio.run(go())


def test_results_leave_no_files_behind() -> None:
    before = set(os.listdir(tempfile.gettempdir()))

    async def go() -> None:
        store = ResultStore(budget=1 << 20)
        for i in range(5):
            await store.put(str(i), b"x" * 1000)
        after = {n for n in os.listdir(tempfile.gettempdir()) if n.startswith("kdqp-result-")}
        assert not after - before  # anonymous files: unlinked at once
        store.close()
        assert store.used == 0 and len(store) == 0

    asyncio.run(go())


def test_extra_bytes_kept_beside_the_result() -> None:
    async def go() -> None:
        store = ResultStore(budget=100)
        await store.put("a", b"r" * 30, b"q" * 20)
        assert store.used == 50 and store.read("a") == b"r" * 30
        assert store.read_extra("a") == b"q" * 20
        assert await _download(store, "a") == b"r" * 30  # downloads stop at the result
        assert await store.put("b", b"s" * 60) == ["a"]  # the extra bytes count
        assert store.read_extra("a") is None and store.read_extra("b") == b""
        with pytest.raises(ResultTooLargeError):
            await store.put("c", b"t" * 60, b"u" * 41)

    asyncio.run(go())
