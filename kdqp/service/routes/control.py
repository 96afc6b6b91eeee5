"""``/v1/control``: online control over a WebSocket, one :class:`kdqp.Controller` per session.

A session is one WebSocket connection to ``ws://<host>:<port>/v1/control``. When
``KDQP_API_TOKEN`` is set, the handshake carries ``Authorization: Bearer <token>`` (as on
the HTTP routes); a missing or wrong token is answered by the error message and close
code 4401.

**First message** (a text frame, or a binary frame holding UTF-8 JSON): the controller
description, a JSON object: a plan request without trajectories, exactly what
:class:`kdqp.Controller` accepts (trajectories and ``q0`` given are ignored). It is checked
like a plan request (strict JSON, the counted limits, full validation through
:func:`kdqp.compile.compile_request` with the service's limits), in a compiling worker
process, never in the event loop, within ``KDQP_COMPILE_TIMEOUT_S``; the controller of a
description that passed is then built in a thread. The description may be
``KDQP_MAX_BODY_BYTES`` long. The answer is one text message::

    {"type": "ready", "protocol": 1, "kind": "carry",
     "robots": [{"name": "left", "joints": 7, "joint_names": ["joint_1", ...]}, ...],
     "n_joints": 14, "targets": 1, "dt": 0.01, "free_joints": 0,
     "framing": ["json", "binary"],
     "limits": {"max_rate_hz": 2000.0, "max_message_bytes": 65536, "idle_timeout_s": 10.0}}

``targets`` is 1 for a carry task (the object's pose) and the number of robots for a track
task (one tool pose per robot, in the order of ``robots``).

**Then each message is one tick** (:meth:`kdqp.Controller.step`), answered by one message
in the framing of the request (a text frame is JSON, a binary frame the binary layout).
JSON request::

    {"q": [n values], "dt": 0.002, "seq": 17,
     "target": {"pose": {"position": [x, y, z], "quat_xyzw": [x, y, z, w]},
                "twist": [wx, wy, wz, vx, vy, vz]},
     "qd_previous": [n values]}

``q``: the measured joints of every robot, concatenated in the order of ``robots`` [rad]
or [m]; ``dt``: the tick (0 < dt ≤ 60) [s]; ``target``: for a carry task one object
``{pose, twist}`` (the object's desired world pose and its world twist ``[ω; v_O]`` [rad/s,
m/s], ``twist`` zeros when left out), for a track task a list of them, one per robot;
``qd_previous`` (optional, or ``null``): the speeds actually held over the previous tick;
``seq`` (optional integer): echoed in the answer (default: the number of ticks answered
before). JSON answer::

    {"type": "tick", "seq": 17, "qd": [[n_1 values], [n_2 values]], "status": "ok",
     "message": "", "task_error": 1.2e-9, "clearance": 0.031, "active": ["left joint_4"],
     "time_s": 4.1e-5}

(:class:`kdqp.controller.Tick`: speeds per robot [rad/s] or [m/s], ``status`` ``ok``,
``relaxed``, ``infeasible`` or ``solver_failed`` (a tick the limits cannot follow is a
normal answer: relaxed, or infeasible with zero speeds), ``clearance`` ``null`` without
collision pairs; ``time_s`` is the controller's own time [s]; with free virtual joints
(``free_joints`` of the ready message > 0) also ``"free": [values]``, the free joints
after the tick).

**Binary framing** (little-endian). Every binary message starts with the 16-byte header
``struct.Struct("<4sBBHHHI")``:

======  =====  ==============================================================
offset  type   field
======  =====  ==============================================================
0       4s     magic ``b"KDQP"``
4       u8     version, 1
5       u8     kind: 1 tick request, 2 tick answer
6       u16    request: flags (bit 0: ``qd_previous`` follows); answer: status
               (0 ok, 1 relaxed, 2 infeasible, 3 solver_failed, 255 other)
8       u16    n: joints of all robots
10      u16    request: T, targets (1 for carry, robots for track); answer: A,
               active joints
12      u32    seq (the answer echoes the request's)
======  =====  ==============================================================

then float64 values: a request holds ``dt, q[n]``, then per target ``position[3],
quat_xyzw[4], twist[6]`` (13 values), then ``qd_previous[n]`` if flag bit 0 is set:
exactly ``16 + 8 (1 + n + 13 T (+ n))`` bytes. An answer holds ``task_error,
clearance`` (NaN: none), ``time_s, qd[n]`` (all robots, concatenated), the F free joint
values (F = ``free_joints`` of the ready message, usually 0), the indices of the A active
joints (into ``qd``, as float64), and then the status message as UTF-8 to the end of the
frame: ``16 + 8 (3 + n + F + A) + len(message)`` bytes.

**Errors.** Every error is one text message, the service's error envelope
(:mod:`kdqp.service.errors`): ``{"error": {"type", "message", "field", "errors"?,
"limit"?}, "seq"?}``. An invalid tick (wrong size, NaN or infinite value, malformed JSON or
header, a quaternion that is not unit, dt out of range) is answered so, naming the field
(``q[3]``, ``target.twist[2]``, ``header.n``), with the tick's ``seq`` when known; **the
session stays open** and the controller is unchanged. Anything else ends the session: the
error message, then a close whose code is 4000 + the HTTP status of the error's type
(:data:`kdqp.service.errors.STATUS_OF`) and whose reason is the type:

=====  ====================  ====================================================
code   error.type            when
=====  ====================  ====================================================
1000                         the client closed the session
4401   Unauthorized          missing or wrong bearer token
4408   RequestTimeout        no message within ``KDQP_CONTROL_IDLE_TIMEOUT_S``
                             (the first one included)
4413   LimitExceeded         a message larger than ``KDQP_CONTROL_MAX_MESSAGE_BYTES``
                             (the description: ``KDQP_MAX_BODY_BYTES``), or a
                             description beyond a counted limit (``limit`` names it)
4422   RequestError, ...     invalid description (``errors`` lists every field)
4429   RateLimited           more ticks than ``KDQP_CONTROL_MAX_RATE_HZ``
4503   Overloaded            ``KDQP_CONTROL_MAX_SESSIONS`` sessions already open
4503   WorkerCrashed,        the description's check failed, the service is
       ShuttingDown,         stopping, or an unexpected error (logged with the
       InternalError         session id)
4504   PlanTimeout           the description's check passed ``KDQP_COMPILE_TIMEOUT_S``
=====  ====================  ====================================================

**Limits** (:class:`~kdqp.service.settings.Settings`): ``control_max_sessions`` open
sessions; ``control_max_rate_hz`` ticks per second per session (a token bucket holding
one second's worth: bursts up to that many); ``control_max_message_bytes`` per tick
message; ``control_idle_timeout_s`` between two messages. A tick runs in the event loop
(tens of µs): sessions share the server's event loop with the HTTP routes.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import struct
import time
import uuid
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple, cast

import numpy as np
import orjson
from fastapi import APIRouter, WebSocket
from starlette.requests import Request
from starlette.types import Message
from starlette.websockets import WebSocketDisconnect

from kdqp.controller import Controller, Tick
from kdqp.errors import KdqpError, RequestError
from kdqp.schemas import QUAT_NORM_TOLERANCE
from kdqp.se3 import Array
from kdqp.service.admission import check_counts, decode_json, limit_error
from kdqp.service.deps import require_token
from kdqp.service.errors import AnswerError, ApiError, internal_answer, kdqp_error_answer
from kdqp.service.settings import Settings
from kdqp.service.state import Service
from kdqp.service.worker import compile_message

log = logging.getLogger("kdqp.service")

router = APIRouter(prefix="/v1", tags=["control"])

#: Version of the message formats (``protocol`` of the ready message, binary header byte 4).
PROTOCOL = 2
#: First bytes of every binary message.
MAGIC = b"KDQP"
#: The binary header: magic, version, kind, flags/status, n, T/A, seq.
HEADER = struct.Struct("<4sBBHHHI")
#: Binary message kinds.
KIND_TICK, KIND_ANSWER = 1, 2
#: Request flag: ``qd_previous`` follows the targets.
FLAG_QD_PREVIOUS = 1
#: Tick statuses by their binary code (255: another status, named in the message).
STATUSES = ("ok", "relaxed", "infeasible", "solver_failed")
OTHER_STATUS = 255
#: float64 values per target in a binary request: position, quaternion, twist.
TARGET_VALUES = 13
#: Longest tick accepted [s].
MAX_TICK_S = 60.0
#: Close code of an error: this plus the HTTP status of its type.
CLOSE_BASE = 4000

_TARGET_PARTS = (("pose.position", 3), ("pose.quat_xyzw", 4), ("twist", 6))
_ZERO_TWIST = [0.0] * 6
_IDENTITY = [0.0, 0.0, 0.0, 1.0]
_STATUS_CODES = {name: code for code, name in enumerate(STATUSES)}
#: The float64 values that start a binary answer: task_error, clearance, time_s.
_ANSWER_HEAD = struct.Struct("<4d")
_NUMBERS = frozenset({float, int})  # JSON numbers (not bool, str, None, lists)


# --------------------------------------------------------------------------- messages


class TickInput(NamedTuple):
    """One decoded tick request (the arguments of :meth:`kdqp.Controller.step`).

    Attributes:
        q: Measured joints (n,). poses: Target poses (T×4×4, world). twists: Their
        twists (T×6). dt: The tick [s]. qd_previous: Speeds held (n,) or ``None``.
        seq: The request's sequence number, or ``None``.
    """

    q: Array
    poses: Array
    twists: Array
    dt: float
    qd_previous: Array | None
    seq: int | None


def _target_field(index: int, count: int, carry: bool) -> str:
    return "target" if carry and count == 1 else f"target[{index}]"


def _payload_field(index: int, n: int, count: int, carry: bool) -> str:
    """Name of value ``index`` of a tick's payload ``dt, q[n], T × 13, qd_previous[n]``."""
    if index == 0:
        return "dt"
    if index <= n:
        return f"q[{index - 1}]"
    rest = index - 1 - n
    if rest >= TARGET_VALUES * count:
        return f"qd_previous[{rest - TARGET_VALUES * count}]"
    target, part = divmod(rest, TARGET_VALUES)
    for name, size in _TARGET_PARTS:
        if part < size:
            return f"{_target_field(target, count, carry)}.{name}[{part}]"
        part -= size
    raise AssertionError("unreachable")  # pragma: no cover


def _check_finite(values: Sequence[float], n: int, count: int, carry: bool) -> None:
    """RequestError naming the first value of a payload that is NaN, infinite or (a JSON
    integer) beyond float64, if any: one ``sum`` when there is none."""
    try:
        if math.isfinite(sum(values)):
            return
    except OverflowError:  # an integer beyond float64
        pass
    for i, value in enumerate(values):
        try:
            finite = math.isfinite(value)
        except OverflowError:
            raise RequestError(_payload_field(i, n, count, carry),
                               "is beyond the float64 range") from None
        if not finite:
            raise RequestError(_payload_field(i, n, count, carry),
                               "is not finite (NaN or infinite)")


def poses_from_values(values: Sequence[float], count: int, carry: bool) -> Array:
    """The target poses of a payload's target blocks, without a numpy call per target.

    Args:
        values: ``count`` blocks of 13 finite numbers, ``position[3] [m], quat_xyzw[4],
            twist[6]`` (the first 7 of each are read).
        count: Targets (T). carry: Whether the task is a carry (names the field).

    Returns:
        (T, 4, 4) world poses, each quaternion normalised (as :func:`kdqp.se3.pose_from`).

    Raises:
        RequestError: a quaternion whose norm is off 1 by more than
            :data:`~kdqp.schemas.QUAT_NORM_TOLERANCE` (named ``target.pose.quat_xyzw``).
    """
    flat: list[float] = []
    for i in range(count):
        px, py, pz, x, y, z, w = values[TARGET_VALUES * i:TARGET_VALUES * i + 7]
        squared = x * x + y * y + z * z + w * w
        norm = math.sqrt(squared)
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise RequestError(f"{_target_field(i, count, carry)}.pose.quat_xyzw",
                               f"quaternion norm {norm:.6g} is not 1 "
                               f"(tolerance {QUAT_NORM_TOLERANCE})")
        s = 2.0 / squared  # the rotation of the normalised quaternion
        xs, ys, zs = x * s, y * s, z * s
        xx, yy, zz, xy, xz, yz = x * xs, y * ys, z * zs, x * ys, x * zs, y * zs
        wx, wy, wz = w * xs, w * ys, w * zs
        flat += (1.0 - (yy + zz), xy - wz, xz + wy, px,
                 xy + wz, 1.0 - (xx + zz), yz - wx, py,
                 xz - wy, yz + wx, 1.0 - (xx + yy), pz,
                 0.0, 0.0, 0.0, 1.0)
    return np.array(flat).reshape(count, 4, 4)


def _dt(value: Any) -> float:
    if type(value) is not float and type(value) is not int:
        raise RequestError("dt", "must be a number [s]")
    if not 0.0 < value <= MAX_TICK_S:  # NaN fails too
        raise RequestError("dt", f"must lie in (0, {MAX_TICK_S:g}] s")
    return float(value)


def _tick_input(values: Sequence[float], n: int, count: int, carry: bool, previous: bool,
                seq: int | None) -> TickInput:
    """The tick of a payload ``dt, q[n], T × 13 target values (, qd_previous[n])`` of
    Python numbers (checked here: finite, dt in range, unit quaternions); a few array
    constructions, no numpy function otherwise (they dominate a tick's decoding when the
    process wakes with cold caches)."""
    _check_finite(values, n, count, carry)
    dt = _dt(values[0])
    end = 1 + n + TARGET_VALUES * count
    blocks = values[1 + n:end]
    poses = poses_from_values(blocks, count, carry)
    twists = [v for i in range(count)
              for v in blocks[TARGET_VALUES * i + 7:TARGET_VALUES * (i + 1)]]
    return TickInput(np.array(values[1:1 + n], dtype=float), poses,
                     np.array(twists, dtype=float).reshape(count, 6), dt,
                     np.array(values[end:], dtype=float) if previous else None, seq)


def _numbers(value: Any, size: int, field: str) -> list[Any]:
    """A JSON list of ``size`` numbers, as it is (RequestError naming the field)."""
    if not isinstance(value, list) or not set(map(type, value)) <= _NUMBERS:
        raise RequestError(field, f"must be a list of {size} numbers")
    if len(value) != size:
        raise RequestError(field, f"has {len(value)} values, expected {size}")
    return value


def _json_target(node: Any, field: str) -> list[Any]:
    """A JSON target's 13 numbers: position, quat_xyzw (identity when left out), twist
    (zeros when left out)."""
    if not isinstance(node, dict):
        raise RequestError(field, "must be an object {pose, twist}")
    pose = node.get("pose")
    if not isinstance(pose, dict):
        raise RequestError(f"{field}.pose", "must be an object {position, quat_xyzw}")
    return [*_numbers(pose.get("position"), 3, f"{field}.pose.position"),
            *_numbers(pose.get("quat_xyzw", _IDENTITY), 4, f"{field}.pose.quat_xyzw"),
            *_numbers(node.get("twist", _ZERO_TWIST), 6, f"{field}.twist")]


def _json_doc(text: str | bytes) -> dict[str, Any]:
    """A JSON tick's object: orjson's, or for what orjson refuses (``NaN`` and
    ``Infinity``, which name their field then, or invalid JSON) the standard library's."""
    try:
        doc = orjson.loads(text)
    except orjson.JSONDecodeError:
        try:
            doc = json.loads(text)
        except (ValueError, RecursionError) as exc:
            reason = exc.msg if isinstance(exc, json.JSONDecodeError) else "not JSON"
            raise RequestError("message", f"invalid JSON: {reason}") from None
    if not isinstance(doc, dict):
        raise RequestError("message", "a tick is a JSON object {q, target, dt}")
    return doc


def parse_json_tick(text: str | bytes, n: int, count: int, carry: bool) -> TickInput:
    """Decode a JSON tick request (module docstring).

    Args:
        text: The message.
        n: Joints of all robots. count: Targets (1 for carry, robots for track).
        carry: Whether ``target`` is one object (else a list of ``count``).

    Raises:
        RequestError: naming the first invalid field.
    """
    doc = _json_doc(text)
    seq = doc.get("seq")
    if seq is not None and (type(seq) is not int or not 0 <= seq < 2**32):
        raise RequestError("seq", "must be an integer in [0, 2^32)")
    q = _numbers(doc.get("q"), n, "q")
    targets = doc.get("target")
    nodes = [targets] if carry else targets
    if not carry and (not isinstance(nodes, list) or len(nodes) != count):
        raise RequestError("target", f"must be a list of {count} objects {{pose, twist}}, "
                           "one per robot")
    blocks = [value for i, node in enumerate(cast(list[Any], nodes))
              for value in _json_target(node, _target_field(i, count, carry))]
    dt = _dt(doc.get("dt"))
    previous = doc.get("qd_previous")
    held = [] if previous is None else _numbers(previous, n, "qd_previous")
    return _tick_input([dt, *q, *blocks, *held], n, count, carry, previous is not None, seq)


def _header_error(fields: tuple[Any, ...], n: int, count: int) -> RequestError:
    """The error of a binary request's header that is not this session's."""
    magic, version, kind, flags, joints, targets, _ = fields
    checks = ((magic == MAGIC, "header.magic", f"must be {MAGIC!r}"),
              (version == PROTOCOL, "header.version", f"must be {PROTOCOL}"),
              (kind == KIND_TICK, "header.kind", f"must be {KIND_TICK} (tick request)"),
              (flags & ~FLAG_QD_PREVIOUS == 0, "header.flags", "unknown flag bits"),
              (joints == n, "header.n", f"is {joints}, the session has {n} joints"),
              (targets == count, "header.targets", f"is {targets}, the session takes "
               f"{count}"))
    field, reason = next((f, r) for ok, f, r in checks if not ok)
    return RequestError(field, reason)


def _binary_header(data: bytes, n: int, count: int) -> tuple[int, int]:
    """Check a binary request's header; its ``(flags, seq)``."""
    if len(data) < HEADER.size:
        raise RequestError("header", f"a binary message starts with a {HEADER.size}-byte "
                           "header")
    fields = HEADER.unpack_from(data)
    magic, version, kind, flags, joints, targets, seq = fields
    if magic != MAGIC or version != PROTOCOL or kind != KIND_TICK or \
            flags & ~FLAG_QD_PREVIOUS or joints != n or targets != count:
        raise _header_error(fields, n, count)
    return flags, seq


def parse_binary_tick(data: bytes, n: int, count: int, carry: bool) -> TickInput:
    """Decode a binary tick request (layout in the module docstring).

    Raises:
        RequestError: naming the header field or the first non-finite value.
    """
    flags, seq = _binary_header(data, n, count)
    previous = bool(flags & FLAG_QD_PREVIOUS)
    values = 1 + n + TARGET_VALUES * count + (n if previous else 0)
    if len(data) != HEADER.size + 8 * values:
        raise RequestError("message", f"{len(data)} bytes; this header announces "
                           f"{HEADER.size + 8 * values}")
    payload = struct.unpack_from(f"<{values}d", data, HEADER.size)
    return _tick_input(payload, n, count, carry, previous, seq)


def _number(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def speeds_of(tick: Tick) -> list[list[float]] | None:
    """The tick's speeds per robot as Python floats, or ``None`` if one is not finite."""
    speeds = [v.tolist() for v in tick.qd]
    if math.isfinite(sum(map(sum, speeds))):  # a float sum overflows to inf, never raises
        return speeds
    return speeds if all(math.isfinite(x) for v in speeds for x in v) else None


def json_answer(tick: Tick, seq: int, speeds: list[list[float]] | None = None) -> str:
    """The JSON answer of a tick (``free``: with free virtual joints only; ``speeds``:
    :func:`speeds_of` the tick, made here when not given)."""
    doc: dict[str, Any] = {"type": "tick", "seq": seq,
                           "qd": [v.tolist() for v in tick.qd] if speeds is None else speeds,
                           "status": tick.status, "message": tick.message,
                           "task_error": _number(tick.task_error),
                           "closure_error": _number(tick.closure_error),
                           "clearance": _number(tick.clearance), "active": list(tick.active),
                           "time_s": tick.time_s}
    if tick.free is not None:
        doc["free"] = tick.free.tolist()
    return orjson.dumps(doc).decode()


def binary_answer(tick: Tick, seq: int, labels: Sequence[str],
                  index: Mapping[str, int] | None = None,
                  speeds: list[list[float]] | None = None) -> bytes:
    """The binary answer of a tick (one ``struct.pack`` of every value).

    Args:
        tick: The tick. seq: Its sequence number (< 2^32).
        labels: The ``robot joint`` label of each joint (to number the active ones).
        index: The position of each label (made from ``labels`` when not given).
        speeds: :func:`speeds_of` the tick (made here when not given).
    """
    where = {label: i for i, label in enumerate(labels)} if index is None else index
    active = [float(where[a]) for a in tick.active if a in where]
    qd = [x for v in (speeds if speeds is not None else [v.tolist() for v in tick.qd])
          for x in v]
    clearance = math.nan if tick.clearance is None else tick.clearance
    closure = math.nan if tick.closure_error is None else tick.closure_error
    values = [tick.task_error, closure, clearance, tick.time_s, *qd,
              *(() if tick.free is None else tick.free.tolist()), *active]
    status = _STATUS_CODES.get(tick.status, OTHER_STATUS)
    return HEADER.pack(MAGIC, PROTOCOL, KIND_ANSWER, status, len(qd), len(active), seq) + \
        struct.pack(f"<{len(values)}d", *values) + tick.message.encode()


def pack_values(values: Sequence[float], n: int, count: int, previous: bool,
                seq: int) -> bytes:
    """A binary tick request of its payload.

    Args:
        values: ``dt, q[n]``, per target ``position[3], quat_xyzw[4], twist[6]``, then
            ``qd_previous[n]`` if ``previous`` (Python floats or numbers).
        n: Joints. count: Targets. previous: Whether ``qd_previous`` ends the values.
        seq: Sequence number (< 2^32).
    """
    head = HEADER.pack(MAGIC, PROTOCOL, KIND_TICK, FLAG_QD_PREVIOUS if previous else 0, n,
                       count, seq)
    return head + struct.pack(f"<{len(values)}d", *values)


def pack_tick(q: Array, targets: Sequence[tuple[Array, Array, Array]], dt: float,
              qd_previous: Array | None = None, seq: int = 0) -> bytes:
    """A binary tick request.

    Args:
        q: Measured joints (n,). targets: Per target ``(position (3,), quat_xyzw (4,),
        twist (6,))``. dt: The tick [s]. qd_previous: Speeds held (n,), or ``None``.
        seq: Sequence number (< 2^32).
    """
    joints = np.asarray(q, dtype=float).ravel().tolist()
    values: list[float] = [float(dt), *joints]
    for p, o, v in targets:
        values += np.concatenate([p, o, v]).astype(float).tolist()
    if qd_previous is not None:
        values += np.asarray(qd_previous, dtype=float).ravel().tolist()
    return pack_values(values, len(joints), len(targets), qd_previous is not None, seq)


def unpack_answer(data: bytes, robot_joints: Sequence[int], labels: Sequence[str],
                  n_free: int = 0) -> tuple[Tick, int]:
    """A binary tick answer as a :class:`~kdqp.controller.Tick` and its ``seq``.

    Args:
        data: The message. robot_joints: Joints per robot (to split ``qd``).
        labels: The ``robot joint`` label of each joint (to name the active ones).
        n_free: Free virtual joints of the session (the ready message's ``free_joints``).

    Raises:
        ValueError: not a binary answer of this protocol.
    """
    if len(data) < HEADER.size + _ANSWER_HEAD.size:
        raise ValueError("not a kdqp control answer (too short)")
    magic, version, kind, status, n, active, seq = HEADER.unpack_from(data)
    if magic != MAGIC or version != PROTOCOL or kind != KIND_ANSWER:
        raise ValueError("not a kdqp control answer")
    task_error, closure, clearance, time_s = _ANSWER_HEAD.unpack_from(data, HEADER.size)
    start = HEADER.size + _ANSWER_HEAD.size
    end = start + 8 * (n + n_free + active)
    if len(data) < end:
        raise ValueError("a kdqp control answer cut short")
    speeds = np.frombuffer(data, dtype="<f8", count=n + n_free, offset=start).astype(float)
    qd, first = [], 0
    for joints in robot_joints:
        qd.append(speeds[first:first + joints])
        first += joints
    free = speeds[n:] if n_free else None
    names = [labels[int(i)] for i in struct.unpack_from(f"<{active}d", data,
                                                        start + 8 * (n + n_free))]
    message = bytes(data[end:]).decode(errors="replace")
    name = STATUSES[status] if status < len(STATUSES) else (message.split(":")[0] or "other")
    return Tick(qd, name, message, task_error, None if math.isnan(clearance) else clearance,
                names, time_s, free, None if math.isnan(closure) else closure), seq


# --------------------------------------------------------------------------- sessions


class _Sessions:
    """Count of the open sessions of one app."""

    def __init__(self) -> None:
        self.open = 0

    def take(self, maximum: int) -> None:
        if self.open >= maximum:
            raise ApiError(503, "Overloaded", f"all {maximum} control sessions are in use "
                           "(KDQP_CONTROL_MAX_SESSIONS); retry later",
                           limit="control_max_sessions")
        self.open += 1


def sessions_of(websocket: WebSocket) -> _Sessions:
    """The session count of the websocket's app (made on first use)."""
    state = websocket.app.state
    found = getattr(state, "control_sessions", None)
    if not isinstance(found, _Sessions):
        found = _Sessions()
        state.control_sessions = found
    return found


class _Bucket:
    """Token bucket of one session: ``rate`` ticks per second, bursts of ``rate``."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self.tokens = max(rate, 1.0)
        self.last = time.monotonic()

    def take(self) -> None:
        now = time.monotonic()
        self.tokens = min(max(self.rate, 1.0), self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens < 1.0:
            raise ApiError(429, "RateLimited", f"more than control_max_rate_hz = "
                           f"{self.rate:g} ticks per second (KDQP_CONTROL_MAX_RATE_HZ)",
                           limit="control_max_rate_hz")
        self.tokens -= 1.0


class Session:
    """One controller and what its messages need (joint counts, labels, tick count).

    Args:
        controller: The session's controller.
    """

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        system = controller.problem.system
        self.carry = system.kind == "carry"
        self.robots = [(r.name, r.joint_names) for r in system.robots]
        self.labels = [f"{name} {joint}" for name, joints in self.robots for joint in joints]
        self.n = len(self.labels)
        #: Position of each label in ``qd`` (the binary answer's active joints).
        self.index = {label: i for i, label in enumerate(self.labels)}
        self.count = 1 if self.carry else len(self.robots)
        self.ticks = 0

    def ready(self, settings: Settings) -> dict[str, Any]:
        """The ready message."""
        return {"type": "ready", "protocol": PROTOCOL, "kind": "carry" if self.carry
                else "track",
                "robots": [{"name": name, "joints": len(joints), "joint_names": joints}
                           for name, joints in self.robots],
                "n_joints": self.n, "targets": self.count, "dt": self.controller.problem.dt,
                "free_joints": self.controller.planner.system.n_free,
                "framing": ["json", "binary"],
                "limits": {"max_rate_hz": settings.control_max_rate_hz,
                           "max_message_bytes": settings.control_max_message_bytes,
                           "idle_timeout_s": settings.control_idle_timeout_s}}

    def parse(self, data: str | bytes) -> TickInput:
        """Decode a tick request in its framing (``bytes``: binary)."""
        if isinstance(data, bytes):
            return parse_binary_tick(data, self.n, self.count, self.carry)
        return parse_json_tick(data, self.n, self.count, self.carry)

    def step(self, given: TickInput) -> Tick:
        """Run the tick."""
        self.ticks += 1
        if self.carry:
            return self.controller.step(given.q, given.poses[0], given.twists[0], given.dt,
                                        given.qd_previous)
        return self.controller.step(given.q, given.poses, given.twists, given.dt,
                                    given.qd_previous)


def _description(doc: dict[str, Any]) -> dict[str, Any]:
    """The description without trajectories and ``q0`` (the controller ignores them)."""
    out = dict(doc)
    robots = out.get("robots")
    if isinstance(robots, list):
        out["robots"] = [{k: v for k, v in r.items() if k != "q0"} if isinstance(r, dict)
                         else r for r in robots]
    task = out.get("task")
    if isinstance(task, dict):
        task = {k: v for k, v in task.items() if k != "trajectory"}
        tools = task.get("tools")
        if isinstance(tools, list):
            task["tools"] = [{k: v for k, v in t.items() if k != "trajectory"}
                             if isinstance(t, dict) else t for t in tools]
        out["task"] = task
    return out


def _probe(description: dict[str, Any]) -> dict[str, Any]:
    """A plan request checking the description: two samples of a constant identity pose."""
    dt: Any = description.get("dt")
    span = float(dt) if isinstance(dt, int | float) and 0 < dt <= MAX_TICK_S else 1.0
    pose = {"position": [0.0, 0.0, 0.0], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}
    hold = {"times": [0.0, span], "poses": [pose, pose]}
    out = json.loads(json.dumps(description))
    task = out.get("task")
    if isinstance(task, dict):
        if task.get("kind") == "carry":
            task["trajectory"] = hold
        for tool in task.get("tools") or []:
            if isinstance(tool, dict):
                tool["trajectory"] = hold
    return cast(dict[str, Any], out)


async def open_session(raw: str | bytes, service: Service, sid: str) -> Session:
    """Check a description in a compiling worker, then build its controller in a thread.

    Raises:
        ApiError, KdqpError: 413, 422 (see the module docstring).
        AnswerError: the compiling worker's refusal (413, 422) or failure (503).
        ServiceError: the worker died or passed ``KDQP_COMPILE_TIMEOUT_S``.
    """
    settings = service.settings
    doc = decode_json(raw.encode() if isinstance(raw, str) else raw)
    if not isinstance(doc, dict):
        raise RequestError("request", "the description must be a JSON object")
    description = _description(doc)
    check_counts(description, settings)
    body = json.dumps(_probe(description)).encode()
    status, answer = await service.compilers.run(compile_message(body, settings, False, sid))
    if status != 200:
        raise AnswerError(status, bytes(answer))
    controller = await asyncio.to_thread(Controller, description)
    return Session(controller)


# --------------------------------------------------------------------------- the route


class _GoneError(Exception):
    """The client left."""


async def _send(websocket: WebSocket, data: str | bytes) -> None:
    try:
        if isinstance(data, bytes):
            await websocket.send_bytes(data)
        else:
            await websocket.send_text(data)
    except (WebSocketDisconnect, RuntimeError, OSError):
        raise _GoneError from None


async def _refuse(websocket: WebSocket, status: int, body: dict[str, Any]) -> None:
    """The error message, then the close ``4000 + status`` (nothing if the client left)."""
    kind = str(body.get("error", {}).get("type", "Error"))
    try:
        await websocket.send_text(json.dumps(body))
        await websocket.close(CLOSE_BASE + status, kind[:100])
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass


class _IdleTimer:
    """The idle timeout of one session's waits for a message: one loop timer for the
    session, moved on only when it fires before the deadline, so that a message costs a
    clock read instead of a timer set and cancelled (``asyncio.timeout``: ≈ 6 µs a message,
    several times that when the process wakes with cold caches). When a wait passes the
    timeout, the session's task is cancelled and :meth:`wait` turns that into the 408.

    Args:
        timeout: Longest wait for a message [s].
    """

    #: A timer may fire this much early (the loop's clock resolution) [s].
    EARLY_S = 1e-3

    def __init__(self, timeout: float) -> None:
        self.timeout = timeout
        self._loop = asyncio.get_running_loop()
        self._task = asyncio.current_task()
        self._deadline = math.inf  # inf: not waiting
        self._handle: asyncio.TimerHandle | None = None
        self._expired = False

    def _fire(self) -> None:
        self._handle = None
        if self._deadline == math.inf:
            return  # not waiting: the next wait sets the timer again
        if self._loop.time() < self._deadline - self.EARLY_S:
            self._handle = self._loop.call_at(self._deadline, self._fire)
            return
        self._expired = True
        if self._task is not None:
            self._task.cancel()

    async def wait(self, websocket: WebSocket) -> Message:
        """The next ASGI message of ``websocket``.

        Raises:
            ApiError: 408, none within the timeout.
        """
        self._deadline = self._loop.time() + self.timeout
        if self._handle is None:
            self._handle = self._loop.call_at(self._deadline, self._fire)
        try:
            return await websocket.receive()
        except asyncio.CancelledError:
            if not self._expired:
                raise
            uncancel = getattr(self._task, "uncancel", None)  # Python ≥ 3.11
            if uncancel is not None:
                uncancel()
            raise ApiError(408, "RequestTimeout", f"no message within "
                           f"control_idle_timeout_s = {self.timeout:g} s "
                           "(KDQP_CONTROL_IDLE_TIMEOUT_S)",
                           limit="control_idle_timeout_s") from None
        finally:
            self._deadline = math.inf

    def close(self) -> None:
        """Stop the timer (the session ends)."""
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None


async def _receive(websocket: WebSocket, settings: Settings, idle: _IdleTimer, *,
                   first: bool) -> str | bytes | None:
    """The next message (``None``: the client left), within the idle timeout and size."""
    message = await idle.wait(websocket)
    if message["type"] == "websocket.disconnect":
        return None
    text = message.get("text")
    data: str | bytes = text if text is not None else (message.get("bytes") or b"")
    size = len(data) if isinstance(data, bytes) else len(data.encode())
    name, field = ("max_body_bytes", "description") if first else \
        ("control_max_message_bytes", "message")
    if size > getattr(settings, name):
        raise limit_error(field, "bytes", size, name, settings)
    return data


async def _answer(websocket: WebSocket, session: Session, data: str | bytes) -> None:
    """Answer one tick request (an invalid one with an error message)."""
    try:
        given = session.parse(data)
        seq = session.ticks if given.seq is None else given.seq
        tick = session.step(given)
    except KdqpError as exc:
        _, body = kdqp_error_answer(exc)
        known = _seq_of(data)
        await _send(websocket, json.dumps(body if known is None else {**body, "seq": known}))
        return
    speeds = speeds_of(tick)
    if speeds is None:
        session.controller.reset()
        await _send(websocket, json.dumps({**kdqp_error_answer(RequestError(
            "q", "the tick's speeds are not finite (the state or target is out of range); "
            "the controller was reset"))[1], "seq": seq}))
        return
    if isinstance(data, bytes):
        await _send(websocket, binary_answer(tick, seq % 2**32, session.labels,
                                             session.index, speeds))
    else:
        await _send(websocket, json_answer(tick, seq, speeds))


def _seq_of(data: str | bytes) -> int | None:
    """The ``seq`` of an invalid request, when it has one."""
    if isinstance(data, bytes):
        has = len(data) >= HEADER.size and data[:4] == MAGIC
        return int(HEADER.unpack_from(data)[-1]) if has else None
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        return None
    seq = doc.get("seq") if isinstance(doc, dict) else None
    return seq if type(seq) is int else None


async def _serve(websocket: WebSocket, session: Session, settings: Settings,
                 idle: _IdleTimer) -> None:
    """Answer ticks until the client leaves (or an error ends the session)."""
    bucket = _Bucket(settings.control_max_rate_hz)
    while (data := await _receive(websocket, settings, idle, first=False)) is not None:
        bucket.take()
        await _answer(websocket, session, data)


@router.websocket("/control")
async def control(websocket: WebSocket) -> None:
    """A control session (module docstring): description, ready, then ticks."""
    service: Service = websocket.app.state.service
    settings = service.settings
    sid = uuid.uuid4().hex
    sessions = sessions_of(websocket)
    held = False
    await websocket.accept()
    idle = _IdleTimer(settings.control_idle_timeout_s)
    try:
        require_token(cast(Request, websocket), settings)  # reads .headers only
        sessions.take(settings.control_max_sessions)
        held = True
        raw = await _receive(websocket, settings, idle, first=True)
        if raw is None:
            return
        session = await open_session(raw, service, sid)
        log.info("control session %s open (%d joints)", sid, session.n)
        await _send(websocket, json.dumps(session.ready(settings)))
        await _serve(websocket, session, settings, idle)
        log.info("control session %s closed by the client after %d ticks", sid,
                 session.ticks)
    except _GoneError:
        log.info("control session %s: the client left", sid)
    except AnswerError as exc:
        await _refuse(websocket, exc.status, json.loads(exc.body))
    except KdqpError as exc:
        await _refuse(websocket, *kdqp_error_answer(exc))
    except Exception:
        log.exception("unexpected error in control session %s", sid)
        await _refuse(websocket, *internal_answer(sid))
    finally:
        idle.close()
        if held:
            sessions.open -= 1


__all__ = ["CLOSE_BASE", "HEADER", "MAGIC", "PROTOCOL", "STATUSES", "Session", "TickInput",
           "binary_answer", "json_answer", "open_session", "pack_tick", "pack_values",
           "parse_binary_tick", "parse_json_tick", "poses_from_values", "router", "speeds_of",
           "unpack_answer"]
