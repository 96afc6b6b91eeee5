"""Online control through the service: a :class:`kdqp.Controller` session over its WebSocket.

Example::

    import kdqp

    with kdqp.Client("http://127.0.0.1:8000") as client, \\
            client.control(description, framing="binary") as session:
        tick = session.step(q, object_pose, object_twist, 0.002)   # a kdqp.controller.Tick
        q_command = np.concatenate(tick.qd)

A session speaks the protocol of :mod:`kdqp.service.routes.control` (``/v1/control``):
the description first (answered ``ready``), then one tick per message, JSON or binary
(``framing``). :class:`ControlSession` is synchronous: the ``websockets`` library's
sans-I/O protocol driven over a blocking socket in the calling thread (:class:`_Wire`;
its sync client would hand every message over from a reading thread, ≈ 0.15 ms more per
round trip at 500 Hz on a busy 2-core machine); :class:`AsyncControlSession` has the same
methods as coroutines (the ``websockets`` asyncio client). Both build and read every
message in :class:`_Protocol` and only add the transport.

Errors are the client's (:mod:`kdqp.client`), read from the service's error message or
close code (4000 + the HTTP status): an invalid tick raises
:class:`~kdqp.client.RemoteRequestError` naming the field and the session stays usable;
a refused description, a wrong token (:class:`~kdqp.client.AuthError`), too many sessions
(:class:`~kdqp.client.ServiceUnavailableError`), the idle timeout or the rate limit end the
session.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import ssl
import time
from collections import deque
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import orjson
from websockets.asyncio.client import ClientConnection as AsyncConnection
from websockets.asyncio.client import connect as connect_async
from websockets.client import ClientProtocol
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.protocol import State
from websockets.uri import parse_uri

from kdqp.client import RemoteError, ServiceUnreachableError, remote_error
from kdqp.controller import Tick
from kdqp.errors import RequestError
from kdqp.schemas import PlanRequest
from kdqp.se3 import Array
from kdqp.service.errors import read_envelope, status_of
from kdqp.service.routes.control import CLOSE_BASE, TARGET_VALUES, pack_values, unpack_answer

#: Default timeout of opening a session and of one tick's answer [s].
DEFAULT_TIMEOUT = 10.0
#: Largest message read from the service [bytes].
MAX_MESSAGE_BYTES = 16 * 2**20
#: Longest wait for the service's side of the closing handshake [s].
CLOSE_TIMEOUT = 2.0

Pose = Array | Sequence[float]

_ZERO_TWIST = [0.0] * 6


def control_url(base_url: str) -> str:
    """The WebSocket address of ``/v1/control`` from the service's base address."""
    url = str(base_url).rstrip("/")
    for http, ws in (("https://", "wss://"), ("http://", "ws://")):
        if url.startswith(http):
            url = ws + url[len(http):]
    return f"{url}/v1/control"


def _description_json(description: PlanRequest | dict[str, Any]) -> str:
    doc = description.model_dump(mode="json", exclude_unset=True) if isinstance(
        description, PlanRequest) else description
    try:
        return json.dumps(doc, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise RequestError("request", f"the description is not finite JSON: {exc}") from None


def _quat_xyzw(r: list[list[float]]) -> list[float]:
    """The unit quaternion ``[x, y, z, w]`` (``w ≥ 0``) of a rotation matrix given as rows
    of Python floats: :func:`kdqp.se3.matrix_to_quat` without a numpy call (encoding a tick
    stays off numpy's per-call cost)."""
    tr = r[0][0] + r[1][1] + r[2][2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s,
             0.25 * s]
    else:
        diagonal = [r[0][0], r[1][1], r[2][2]]
        i = diagonal.index(max(diagonal))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i][i] - r[j][j] - r[k][k], 1e-300))
        q = [0.0, 0.0, 0.0, (r[k][j] - r[j][k]) / s]
        q[i] = 0.25 * s
        q[j] = (r[j][i] + r[i][j]) / s
        q[k] = (r[k][i] + r[i][k]) / s
    scale = (-1.0 if q[3] < 0.0 else 1.0) / math.sqrt(sum(v * v for v in q))
    return [v * scale for v in q]


def _float64(values: Any) -> Array:
    """``values`` as a float64 array (a float64 array as it is: no conversion call)."""
    if type(values) is np.ndarray and values.dtype == np.float64:
        return values
    return np.asarray(values, dtype=float)


def _position_quat(pose: Pose, field: str) -> list[float]:
    """``position + quat_xyzw`` (7 floats) of a 4×4 pose, or of ``[x, y, z, qx, qy, qz,
    qw]``."""
    a = _float64(pose)
    if a.shape == (4, 4):
        rows = a.tolist()
        return [rows[0][3], rows[1][3], rows[2][3], *_quat_xyzw(rows)]
    if a.shape == (7,):
        return cast(list[float], a.tolist())
    raise RequestError(field, f"a pose is 4×4 or (position, quat_xyzw) (7,), not {a.shape}")


def _closed_error(code: int | None, reason: str | None) -> RemoteError:
    """The error of a session the service closed without an error message."""
    if code is not None and code >= CLOSE_BASE:
        kind = reason or "Error"
        return remote_error(code - CLOSE_BASE, {"error": {
            "type": kind, "message": f"the service closed the session ({code} {kind})"}})
    return ServiceUnreachableError(f"the control session closed ({code} {reason or ''})",
                                   status=None)


def _handshake_error(exc: Exception, url: str) -> RemoteError:
    if isinstance(exc, InvalidStatus):
        status = exc.response.status_code
        try:
            body = json.loads(exc.response.body or b"")
        except ValueError:
            body = None
        return remote_error(status, body, text=f"WebSocket handshake refused ({status})")
    return ServiceUnreachableError(f"cannot open a control session at {url}: {exc}",
                                   status=None)


class _Wire:
    """A WebSocket client connection driven in the calling thread: websockets' sans-I/O
    :class:`~websockets.client.ClientProtocol` over a blocking socket (``TCP_NODELAY``).

    Pings are answered whenever the connection reads (the service's idle timeout is
    shorter than its ping timeout).

    Args:
        url: ``ws://`` or ``wss://`` address.
        headers: Extra handshake headers.
        timeout: Longest connect and handshake [s].

    Raises:
        InvalidHandshake: the service refused the upgrade (e.g. ``InvalidStatus``).
        OSError, TimeoutError: no connection.
    """

    def __init__(self, url: str, headers: dict[str, str] | None, timeout: float) -> None:
        uri = parse_uri(url)
        sock = socket.create_connection((uri.host, uri.port), timeout)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if uri.secure:
            sock = ssl.create_default_context().wrap_socket(sock, server_hostname=uri.host)
        self.sock = sock
        self.protocol = ClientProtocol(uri, max_size=MAX_MESSAGE_BYTES)
        self.messages: deque[str | bytes] = deque()
        self._partial: tuple[Opcode, bytearray] | None = None
        self._response: Response | None = None
        request = self.protocol.connect()
        for key, value in (headers or {}).items():
            request.headers[key] = value
        self.protocol.send_request(request)
        try:
            self._flush()
            deadline = time.monotonic() + timeout
            while self._response is None and self.protocol.state is State.CONNECTING:
                self._read(deadline)
        except BaseException:
            sock.close()
            raise
        if self.protocol.handshake_exc is not None:
            sock.close()
            raise self.protocol.handshake_exc

    def _flush(self) -> None:
        for chunk in self.protocol.data_to_send():
            if chunk:
                self.sock.sendall(chunk)
            else:  # end of stream
                with contextlib.suppress(OSError):
                    self.sock.shutdown(socket.SHUT_WR)

    def _read(self, deadline: float) -> None:
        """One read from the socket, its events handled (TimeoutError past ``deadline``)."""
        self.sock.settimeout(max(deadline - time.monotonic(), 1e-4))
        data = self.sock.recv(1 << 16)
        if data:
            self.protocol.receive_data(data)
        else:
            self.protocol.receive_eof()
        for event in self.protocol.events_received():
            if isinstance(event, Response):
                self._response = event
            elif isinstance(event, Frame):
                self._frame(event)
        self._flush()  # pongs, the closing handshake

    def _frame(self, frame: Frame) -> None:
        if frame.opcode is Opcode.TEXT or frame.opcode is Opcode.BINARY:
            self._partial = (frame.opcode, bytearray(frame.data))
        elif frame.opcode is Opcode.CONT and self._partial is not None:
            self._partial[1].extend(frame.data)
        else:
            return
        if frame.fin and self._partial is not None:
            opcode, data = self._partial
            self._partial = None
            self.messages.append(data.decode() if opcode is Opcode.TEXT else bytes(data))

    def send(self, message: str | bytes) -> None:
        """Send one message (ConnectionError once the connection is closing)."""
        if self.protocol.state is not State.OPEN:
            raise ConnectionError("the WebSocket connection is closing")
        if isinstance(message, str):
            self.protocol.send_text(message.encode())
        else:
            self.protocol.send_binary(message)
        self._flush()

    def recv(self, timeout: float) -> str | bytes:
        """The next message (ConnectionClosed once none is left and the connection closed;
        TimeoutError after ``timeout`` [s])."""
        deadline = time.monotonic() + timeout
        while not self.messages:
            if self.protocol.state is State.CLOSED:
                raise self.protocol.close_exc
            self._read(deadline)
        return self.messages.popleft()

    def close(self) -> None:
        """The closing handshake (code 1000), then the socket closed."""
        try:
            if self.protocol.state is State.OPEN:
                self.protocol.send_close(1000)
                self._flush()
            deadline = time.monotonic() + CLOSE_TIMEOUT
            while self.protocol.state is not State.CLOSED and time.monotonic() < deadline:
                self._read(deadline)
        except (OSError, TimeoutError):
            pass
        finally:
            self.sock.close()


class _Protocol:
    """What both sessions share: the messages they send and how they read the answers.

    Args:
        framing: ``"json"`` or ``"binary"`` (module docstring of
            :mod:`kdqp.service.routes.control`).
    """

    def __init__(self, framing: str) -> None:
        if framing not in ("json", "binary"):
            raise ValueError("framing is 'json' or 'binary'")
        self.framing = framing
        self.ready: dict[str, Any] = {}
        self._seq = 0

    def _read_ready(self, message: str | bytes) -> None:
        doc = json.loads(message)
        if not isinstance(doc, dict) or doc.get("type") != "ready":
            raise self._error(doc)
        self.ready = doc
        self.carry = doc["kind"] == "carry"
        self.joints = [int(r["joints"]) for r in doc["robots"]]
        self.labels = [f"{r['name']} {j}" for r in doc["robots"] for j in r["joint_names"]]
        #: Free virtual joints of the session (their values come with every tick).
        self.free_joints = int(doc.get("free_joints", 0))

    @property
    def robots(self) -> list[str]:
        """Robot names, in the order of :attr:`Tick.qd`."""
        return [str(r["name"]) for r in self.ready.get("robots", [])]

    @staticmethod
    def _error(doc: Any) -> RemoteError:
        error = read_envelope(doc)
        if error is None:
            return RemoteError("the service answered an unknown message", status=None,
                               kind="InvalidAnswer")
        return remote_error(status_of(error["type"], 422), doc)

    def _targets(self, target_pose: Any, target_twist: Any) -> list[float]:
        """Per target ``position[3], quat_xyzw[4], twist[6]``, as one list."""
        if self.carry:
            pairs = [(target_pose, target_twist)]
        else:
            poses = list(target_pose)
            twists = [None] * len(poses) if target_twist is None else list(target_twist)
            if len(twists) != len(poses):
                raise RequestError("target_twist", f"{len(twists)} twists for {len(poses)} "
                                   "poses")
            pairs = list(zip(poses, twists, strict=True))
        out: list[float] = []
        for pose, twist in pairs:
            out += _position_quat(pose, "target_pose")
            v = _ZERO_TWIST if twist is None else _float64(twist).ravel().tolist()
            if len(v) != 6:
                raise RequestError("target_twist", f"a twist has 6 values, not {len(v)}")
            out += v
        return out

    def _encode(self, q: Array, target_pose: Any, target_twist: Any, dt: float,
                qd_previous: Array | None) -> str | bytes:
        """The tick request (one sequence number more)."""
        self._seq = (self._seq + 1) % 2**32
        blocks = self._targets(target_pose, target_twist)
        joints = _float64(q).ravel().tolist()
        held = None if qd_previous is None else _float64(qd_previous).ravel().tolist()
        if self.framing == "binary":
            return pack_values([float(dt), *joints, *blocks, *(held or ())], len(joints),
                               len(blocks) // TARGET_VALUES, held is not None, self._seq)
        docs = [{"pose": {"position": blocks[i:i + 3], "quat_xyzw": blocks[i + 3:i + 7]},
                 "twist": blocks[i + 7:i + 13]} for i in range(0, len(blocks), TARGET_VALUES)]
        doc: dict[str, Any] = {"q": joints, "dt": float(dt),
                               "target": docs[0] if self.carry else docs, "seq": self._seq}
        if held is not None:
            doc["qd_previous"] = held
        if math.isfinite(sum(joints) + sum(blocks) + sum(held or ())):
            return orjson.dumps(doc).decode()
        return json.dumps(doc)  # NaN and Infinity as such: the service names the field

    def _decode(self, message: str | bytes) -> Tick:
        """The tick of an answer (an error message raised)."""
        if isinstance(message, bytes):
            tick, seq = unpack_answer(message, self.joints, self.labels, self.free_joints)
        else:
            doc = orjson.loads(message)
            if not isinstance(doc, dict) or doc.get("type") != "tick":
                raise self._error(doc)
            seq = int(doc["seq"])
            clearance, closure = doc.get("clearance"), doc.get("closure_error")
            free = doc.get("free")
            tick = Tick([np.array(v, dtype=float) for v in doc["qd"]], str(doc["status"]),
                        str(doc["message"]), float(doc["task_error"] or 0.0),
                        None if clearance is None else float(clearance),
                        [str(a) for a in doc["active"]], float(doc["time_s"]),
                        None if free is None else np.array(free, dtype=float),
                        None if closure is None else float(closure))
        if seq != self._seq:
            raise RemoteError(f"answer {seq} to tick {self._seq}", status=None,
                              kind="InvalidAnswer")
        return tick


class ControlSession(_Protocol):
    """A synchronous control session (``/v1/control``); :meth:`kdqp.Client.control` opens it.

    Args:
        url: ``ws://`` or ``wss://`` address of ``/v1/control`` (:func:`control_url`).
        description: The controller description (what :class:`kdqp.Controller` takes).
        headers: Handshake headers (``Authorization: Bearer <token>``).
        framing: ``"json"`` or ``"binary"``.
        timeout: Longest wait for the session to open and for each answer [s].

    Raises:
        RemoteError: the service refused the description (:class:`RemoteRequestError`),
            the token (:class:`AuthError`) or the session (:class:`ServiceUnavailableError`).
    """

    def __init__(self, url: str, description: PlanRequest | dict[str, Any], *,
                 headers: dict[str, str] | None = None, framing: str = "json",
                 timeout: float = DEFAULT_TIMEOUT) -> None:
        super().__init__(framing)
        text = _description_json(description)
        self.timeout = timeout
        try:
            self._ws = _Wire(url, headers, timeout)
        except (InvalidHandshake, OSError, TimeoutError) as exc:
            raise _handshake_error(exc, url) from None
        try:
            self._send(text)
            self._read_ready(self._recv())
        except BaseException:
            self.close()
            raise

    def _send(self, message: str | bytes) -> None:
        """Send; if the service closed the session, its error is read by :meth:`_recv`."""
        with contextlib.suppress(ConnectionClosed, OSError):
            self._ws.send(message)

    def _recv(self) -> str | bytes:
        try:
            return self._ws.recv(self.timeout)
        except TimeoutError:
            raise RemoteError(f"no answer within {self.timeout:g} s", status=None,
                              kind="Timeout") from None
        except (ConnectionClosed, OSError):
            protocol = self._ws.protocol
            raise _closed_error(protocol.close_code, protocol.close_reason) from None

    def step(self, q_measured: Array, target_pose: Pose | Sequence[Pose],
             target_twist: Any, dt: float, qd_previous: Array | None = None) -> Tick:
        """One tick through the service (the arguments of :meth:`kdqp.Controller.step`).

        Args:
            q_measured: Joints of every robot, concatenated (n,) [rad] or [m].
            target_pose: Carry: the object's desired pose (4×4, world, or ``[x, y, z, qx,
                qy, qz, qw]``); track: one per robot.
            target_twist: Its world twist ``[ω; v_O]`` (6,), or one per robot (``None``:
                zeros).
            dt: The tick [s].
            qd_previous: Speeds held over the previous tick (n,), if measured.

        Returns:
            The :class:`~kdqp.controller.Tick` the service's controller answered.

        Raises:
            RemoteRequestError: an invalid tick (the session stays usable).
            RemoteError: the session ended (idle timeout, rate limit, ...).
        """
        self._send(self._encode(q_measured, target_pose, target_twist, dt, qd_previous))
        return self._decode(self._recv())

    def close(self) -> None:
        """End the session (close code 1000)."""
        self._ws.close()

    def __enter__(self) -> ControlSession:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class AsyncControlSession(_Protocol):
    """An asynchronous control session: :meth:`open`, then ``await session.step(...)``.

    Args:
        framing: ``"json"`` or ``"binary"``.
        timeout: Longest wait for each answer [s].
    """

    def __init__(self, framing: str = "json", timeout: float = DEFAULT_TIMEOUT) -> None:
        super().__init__(framing)
        self.timeout = timeout
        self._ws: AsyncConnection | None = None

    @classmethod
    async def open(cls, url: str, description: PlanRequest | dict[str, Any], *,
                   headers: dict[str, str] | None = None, framing: str = "json",
                   timeout: float = DEFAULT_TIMEOUT) -> AsyncControlSession:
        """Open a session (the arguments of :class:`ControlSession`)."""
        session = cls(framing, timeout)
        text = _description_json(description)
        try:
            session._ws = await connect_async(url, additional_headers=headers,
                                              compression=None, open_timeout=timeout,
                                              max_size=MAX_MESSAGE_BYTES, proxy=None)
        except (InvalidHandshake, OSError, TimeoutError) as exc:
            raise _handshake_error(exc, url) from None
        try:
            await session._send(text)
            session._read_ready(await session._recv())
        except BaseException:
            await session.close()
            raise
        return session

    def _connection(self) -> AsyncConnection:
        if self._ws is None:
            raise RemoteError("the session is not open", status=None, kind="NotOpen")
        return self._ws

    async def _send(self, message: str | bytes) -> None:
        """Send; if the service closed the session, its error is read by :meth:`_recv`."""
        with contextlib.suppress(ConnectionClosed):
            await self._connection().send(message)

    async def _recv(self) -> str | bytes:
        ws = self._connection()
        try:
            return await asyncio.wait_for(ws.recv(), self.timeout)
        except ConnectionClosed:
            raise _closed_error(ws.close_code, ws.close_reason) from None
        except asyncio.TimeoutError:
            raise RemoteError(f"no answer within {self.timeout:g} s", status=None,
                              kind="Timeout") from None

    async def step(self, q_measured: Array, target_pose: Pose | Sequence[Pose],
                   target_twist: Any, dt: float, qd_previous: Array | None = None) -> Tick:
        """One tick through the service (see :meth:`ControlSession.step`)."""
        await self._send(self._encode(q_measured, target_pose, target_twist, dt, qd_previous))
        return self._decode(await self._recv())

    async def close(self) -> None:
        """End the session (close code 1000)."""
        if self._ws is not None:
            await self._ws.close()

    async def __aenter__(self) -> AsyncControlSession:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()


__all__ = ["AsyncControlSession", "ControlSession", "control_url"]
