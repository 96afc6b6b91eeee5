"""Planning worker processes: the worker's main loop and the server's handle on one worker.

Plans are CPU-bound and native code (python-fcl) may hang or crash while holding the
GIL, so plans never run in the server process: each runs in a worker process, a fresh
interpreter (like multiprocessing's ``spawn``, but without re-importing the server's
``__main__``). The server talks to a worker over a socket pair with
:mod:`multiprocessing.connection`'s framing (4-byte big-endian length, then the
message), read and written through :mod:`asyncio` streams so the event loop never blocks
on a worker. The server sends a worker pickled requests; a worker answers with plain
bytes (a one-letter kind, packed integers, the JSON body), never a pickle, so even a
worker subverted through native code cannot run code in the server.

A worker does one of two jobs per message: admit a request body (decode, count and
:func:`~kdqp.compile.compile_request`; the service keeps a small pool of such workers, so
that validation, which holds the GIL for long, never runs in the server) and answer the
pickled problem, which the server forwards unopened; or plan such a problem.

An unexpected exception is logged by the worker with the request id and its traceback,
and answered as 503 ``InternalError`` carrying only that id.

Each worker may have an address-space cap (``RLIMIT_AS``, ``KDQP_WORKER_MEMORY_MB``), set
first thing in its interpreter. A plan that needs more (``MemoryError``) is answered 413
``LimitExceeded`` (limit ``worker_memory_mb``) and the worker retires: the pool replaces it,
as it does a worker killed by the kernel (503 ``WorkerCrashed`` naming the signal).

This module imports only the standard library and :mod:`kdqp.service.errors` at the top;
:mod:`kdqp`'s planner is imported inside the worker.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import io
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
import types
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

from kdqp.service.errors import envelope, internal_answer, kdqp_error_answer

if TYPE_CHECKING:
    from kdqp.compile import PlanProblem

log = logging.getLogger("kdqp.service")

#: Progress callback of a running plan: ``(done_samples, total_samples)``.
Progress = Callable[[int, int], None]

#: Directory holding the ``kdqp`` package (put on the workers' ``PYTHONPATH``).
_SOURCE_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: Least interval between two progress messages of a worker [s].
PROGRESS_INTERVAL = 0.05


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
            ``"raise"`` (an unexpected Python exception), ``"sleep:<s>"`` (sleep [s]),
            ``"alloc:<MB>"`` (hold that much memory).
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
    elif hook.startswith("alloc:"):  # hold this many MB (a plan needing much memory)
        block = bytearray(int(min(max(float(hook[6:]), 0.0), 1e6) * 2**20))
        block[::4096] = b"x" * len(block[::4096])


def _progress_sender(conn: Connection) -> Progress:
    """A progress callback sending at most one message per :data:`PROGRESS_INTERVAL`."""
    last = 0.0

    def progress(done: int, total: int) -> None:
        nonlocal last
        now = time.monotonic()
        if done >= total or now - last >= PROGRESS_INTERVAL:
            last = now
            conn.send_bytes(b"P" + struct.pack("!qq", int(done), int(total)))

    return progress


def run_plan(problem: PlanProblem, progress: Progress | None = None) -> bytes:
    """Plan one admitted request and return the result's JSON.

    Args:
        problem: The compiled :class:`~kdqp.compile.PlanProblem` admission produced
            (:func:`kdqp.service.admission.admit`); it is not parsed again.
        progress: Called with ``(done_samples, total_samples)``.
    """
    from kdqp.api import run_problem
    from kdqp.schemas import PlanResult

    result = run_problem(problem, progress=progress)
    return PlanResult.__pydantic_serializer__.to_json(result)


def memory_answer(cap_mb: int | None) -> tuple[int, dict[str, Any]]:
    """Status and body of a plan that ran out of its worker's memory (413)."""
    cap = f"worker_memory_mb = {cap_mb}" if cap_mb else "the memory available"
    return 413, envelope("LimitExceeded", f"the plan needs more memory than {cap} allows "
                         "(KDQP_WORKER_MEMORY_MB); its worker was replaced",
                         limit="worker_memory_mb")


def _answer_of_failure(what: str, request_id: str | None) -> tuple[int, bytes, bool]:
    """The answer for the exception being handled: ``(status, JSON body, retire)``."""
    from kdqp.errors import KdqpError

    exc = sys.exc_info()[1]
    retire = False
    if isinstance(exc, MemoryError):
        log.warning("%s ran out of memory (request_id %s); this worker retires", what,
                    request_id)
        (status, body), retire = memory_answer(_memory_cap_mb()), True
    elif isinstance(exc, KdqpError):
        status, body = kdqp_error_answer(exc)
    else:  # a bug, or an input the core did not foresee
        log.exception("unexpected error in %s (request_id %s)", what, request_id)
        status, body = internal_answer(request_id)
    return status, json.dumps(body).encode(), retire


def _plan(blob: bytes, hook: str | None, request_id: str | None,
          conn: Connection) -> tuple[int, bytes, bool]:
    """Run one plan: ``(HTTP status, JSON body, whether this worker must retire)``."""
    try:
        _apply_hook(hook)
        return 200, run_plan(pickle.loads(blob), _progress_sender(conn)), False
    except Exception:
        return _answer_of_failure("a plan", request_id)


def _compile(body: bytes, settings: Any, want_request: bool,
             request_id: str | None) -> tuple[int, bytes, bool]:
    """Admit one request body: ``(status, answer, retire)``.

    The answer of a 200 is :func:`compiled_answer`'s layout: the pickled
    :class:`~kdqp.compile.PlanProblem` (opaque to the server, which forwards it to a
    planning worker) and, if ``want_request``, the validated request's JSON.
    """
    from kdqp.service.admission import validate_plan_request

    try:
        problem = validate_plan_request(body, settings)
        blob = dumps(problem)
        request = problem.request.model_dump_json().encode() if want_request else b""
        return 200, struct.pack("!Q", len(blob)) + blob + request, False
    except Exception:
        return _answer_of_failure("checking a request", request_id)


def split_compiled(answer: memoryview) -> tuple[bytes, bytes]:
    """The pickled problem and the request JSON of a compile answer."""
    (size,) = struct.unpack("!Q", answer[:8])
    return bytes(answer[8:8 + size]), bytes(answer[8 + size:])


def plan_message(blob: bytes, hook: str | None, request_id: str | None) -> tuple[Any, ...]:
    """The message asking a worker to plan a compiled problem."""
    return ("plan", blob, hook, request_id)


def compile_message(body: bytes, settings: Any, want_request: bool,
                    request_id: str | None) -> tuple[Any, ...]:
    """The message asking a worker to admit a request body (decode, count, compile)."""
    return ("compile", body, settings, want_request, request_id)


def _memory_cap_mb() -> int | None:
    try:
        import resource
    except ImportError:
        return None
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    return None if soft == resource.RLIM_INFINITY else soft // 2**20


def limit_memory(cap_mb: int) -> None:
    """Cap this process's address space at ``cap_mb`` [MB] (``RLIMIT_AS``; 0: no cap)."""
    if cap_mb <= 0:
        return
    try:
        import resource
    except ImportError:  # not POSIX: no cap
        return
    size = cap_mb * 2**20
    hard = resource.getrlimit(resource.RLIMIT_AS)[1]
    if hard != resource.RLIM_INFINITY:
        size = min(size, hard)
    resource.setrlimit(resource.RLIMIT_AS, (size, hard))


def worker_main_fd(fd: int, warm_up: bool = True, role: str = "plan") -> None:
    """Entry point of a worker interpreter: :func:`worker_main` on socket ``fd``.

    ``role`` (``"plan"`` or ``"compile"``) only names the process (in its command line).
    """
    worker_main(Connection(fd), warm_up)


def worker_main(conn: Connection, warm_up: bool = True) -> None:
    """Entry point of a worker process: admit or plan requests until the pipe closes.

    Args:
        conn: The worker's end of the pipe.
        warm_up: Run a tiny plan before reporting ready (first plans are slower).
    """
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops its workers itself
    logging.basicConfig(level=logging.INFO,
                        format=f"kdqp worker {os.getpid()}: %(levelname)s %(message)s")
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
        kind, *args = message
        del message
        if kind == "compile":
            body_in, settings, want_request, request_id = args
            status, body, retire = _compile(body_in, settings, want_request, request_id)
            del body_in
        else:
            blob, hook, request_id = args
            status, body, retire = _plan(blob, hook, request_id, conn)
            del blob
        del args
        try:
            conn.send_bytes((b"X" if retire else b"D") + struct.pack("!H", status) + body)
        except OSError:
            return
        if retire:
            return


# --------------------------------------------------------------------------- server side


class _Pickler(pickle.Pickler):
    """A pickler that sends a module by its name (a problem may cache a kernel module)."""

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, types.ModuleType):
            return importlib.import_module, (obj.__name__,)
        return NotImplemented


def dumps(obj: Any) -> bytes:
    """``obj`` pickled for a worker (modules by name)."""
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buffer.getvalue()


def _worker_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([_SOURCE_ROOT, *filter(None, [env.get("PYTHONPATH")])])
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


class Worker:
    """One worker process (a fresh interpreter) and the server's end of its socket pair.

    Args:
        warm_up: Forwarded to :func:`worker_main`.
        memory_mb: Address-space cap of the process [MB] (0: none), set before it reports
            ready.
        role: ``"plan"`` or ``"compile"`` (shown in the process's command line).
    """

    def __init__(self, *, warm_up: bool = True, memory_mb: int = 0,
                 role: str = "plan") -> None:
        parent, child = socket.socketpair()
        code = (f"from kdqp.service.worker import limit_memory, worker_main_fd; "
                f"limit_memory({int(memory_mb)}); "
                f"worker_main_fd({child.fileno()}, {warm_up!r}, {role!r})")
        self.process = subprocess.Popen([sys.executable, "-c", code], pass_fds=[child.fileno()],
                                        env=_worker_env(), stdin=subprocess.DEVNULL,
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
        data = memoryview(await self._reader.readexactly(size))  # no copies of a result
        kind = bytes(data[:1])
        if kind == b"P":
            return ("progress", *struct.unpack("!qq", data[1:]))
        if kind == b"R":
            return ("ready", *struct.unpack("!q", data[1:]))
        if kind in (b"D", b"X"):  # X: the answer, and the worker retires
            return ("result", struct.unpack("!H", data[1:3])[0], data[3:], kind == b"X")
        raise ConnectionError(f"unknown message {kind!r} from a worker")

    async def _send(self, obj: Any) -> None:
        assert self._writer is not None
        data = dumps(obj)
        if len(data) > 0x7FFFFFFF:
            header = struct.pack("!i", -1) + struct.pack("!Q", len(data))
        else:
            header = struct.pack("!i", len(data))
        self._writer.write(header + data)
        await self._writer.drain()

    async def run(self, message: tuple[Any, ...],
                  progress: Progress | None) -> tuple[int, memoryview, bool]:
        """Send a message (:func:`plan_message`, :func:`compile_message`) and wait for its
        answer (no deadline here).

        Returns:
            ``(HTTP status, JSON body, whether the worker retires)``; the body is a view
            of the message received (not copied).
        """
        await self._send(message)
        while True:
            message = await self._recv()
            if message[0] == "progress":
                if progress is not None:
                    progress(message[1], message[2])
                continue
            return int(message[1]), message[2], bool(message[3])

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
        if code >= 0:
            return f"exit code {code}"
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = "unknown"
        cause = ": killed, e.g. out of memory" if -code == signal.SIGKILL else ""
        return f"signal {-code}, {name}{cause}"


__all__ = ["Progress", "Worker", "compile_message", "plan_message", "run_plan",
           "split_compiled", "worker_main", "worker_main_fd"]
