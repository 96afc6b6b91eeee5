"""Job results on disk, within a byte budget, evicted oldest first, read in chunks.

A finished job's result (its JSON, as the worker answered it), with optional extra bytes
after it (the job's request, for its viewer page), is written to an anonymous temporary
file (unlinked at once, so nothing is left behind even if the
service is killed) and only its size is kept in memory. The results together hold at
most ``budget`` bytes (``KDQP_JOB_STORE_MB``): storing one more evicts the oldest ones
first; a result larger than the whole budget is refused. Readers get their own
duplicate of the file descriptor and read it with ``pread`` in a thread, so any number
of clients can download one result at once, each holding one chunk in memory, and an
eviction during a download does not cut it short.
"""

from __future__ import annotations

import os
import tempfile
from collections import OrderedDict
from collections.abc import AsyncIterator

from anyio import to_thread

#: Bytes read from disk at a time by a download.
CHUNK_BYTES = 1 << 20


class ResultTooLargeError(Exception):
    """A result larger than the whole budget of the store.

    Attributes:
        size: Its size [bytes].
        budget: The store's budget [bytes].
    """

    def __init__(self, size: int, budget: int) -> None:
        super().__init__(f"result of {size} bytes, budget {budget} bytes")
        self.size = size
        self.budget = budget


class ResultReader:
    """One download of a stored result: its size and its bytes in chunks.

    Args:
        fd: A file descriptor of its own (closed by :meth:`close` or at the end).
        size: Size of the result [bytes].
    """

    def __init__(self, fd: int, size: int) -> None:
        self._fd: int | None = fd
        self.size = size

    async def chunks(self) -> AsyncIterator[bytes]:
        """The result's bytes, :data:`CHUNK_BYTES` at a time (read in a thread)."""
        try:
            offset = 0
            while offset < self.size and self._fd is not None:
                chunk = await to_thread.run_sync(os.pread, self._fd,
                                                 min(CHUNK_BYTES, self.size - offset), offset)
                if not chunk:
                    break
                offset += len(chunk)
                yield chunk
        finally:
            self.close()

    def close(self) -> None:
        """Release the file descriptor."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class ResultStore:
    """Results by key, on disk, at most ``budget`` bytes together.

    Args:
        budget: Largest total size [bytes].
    """

    def __init__(self, budget: int) -> None:
        self.budget = budget
        # key -> (fd, size of the result, size of the extra bytes after it)
        self._files: OrderedDict[str, tuple[int, int, int]] = OrderedDict()
        self.used = 0

    def __len__(self) -> int:
        return len(self._files)

    def __contains__(self, key: object) -> bool:
        return key in self._files

    async def put(self, key: str, body: bytes | memoryview, extra: bytes = b"") -> list[str]:
        """Store ``body`` (and ``extra`` after it) under ``key`` (written in a thread).

        Args:
            key: Its key.
            body: The result.
            extra: Bytes kept with it (:meth:`read_extra`), counted in the budget.

        Returns:
            The keys evicted to make room (oldest first).

        Raises:
            ResultTooLargeError: ``body`` is larger than the whole budget.
            OSError: the file could not be written (nothing is stored).
        """
        size = len(body) + len(extra)
        if size > self.budget:
            raise ResultTooLargeError(size, self.budget)
        evicted = []
        while self._files and self.used + size > self.budget:
            old = next(iter(self._files))
            self.discard(old)
            evicted.append(old)
        self.used += size  # taken now: a concurrent put sees it
        try:
            fd = _anonymous_file()
        except BaseException:
            self.used -= size
            raise
        try:
            await to_thread.run_sync(_write_all, fd, body, extra)
        except BaseException:
            os.close(fd)
            self.used -= size
            raise
        self._files[key] = (fd, len(body), len(extra))
        return evicted

    def reader(self, key: str) -> ResultReader | None:
        """A download of the result, or ``None`` when it is not (or no longer) stored."""
        entry = self._files.get(key)
        return None if entry is None else ResultReader(os.dup(entry[0]), entry[1])

    def read_extra(self, key: str) -> bytes | None:
        """The extra bytes stored with the result (blocking), or ``None``."""
        entry = self._files.get(key)
        return None if entry is None else os.pread(entry[0], entry[2], entry[1])

    def read(self, key: str) -> bytes | None:
        """The whole result (blocking; for small results and tests), or ``None``."""
        entry = self._files.get(key)
        return None if entry is None else os.pread(entry[0], entry[1], 0)

    def discard(self, key: str) -> None:
        """Forget the result of ``key`` (downloads under way finish)."""
        entry = self._files.pop(key, None)
        if entry is not None:
            os.close(entry[0])
            self.used -= entry[1] + entry[2]

    def close(self) -> None:
        """Forget every result."""
        for key in list(self._files):
            self.discard(key)


def _anonymous_file() -> int:
    """A descriptor of a new temporary file without a name (nothing left behind)."""
    fd, path = tempfile.mkstemp(prefix="kdqp-result-")
    os.unlink(path)
    return fd


def _write_all(fd: int, *parts: bytes | memoryview) -> None:
    for part in parts:
        view = memoryview(part)
        while view:
            view = view[os.write(fd, view):]


__all__ = ["CHUNK_BYTES", "ResultReader", "ResultStore", "ResultTooLargeError"]
