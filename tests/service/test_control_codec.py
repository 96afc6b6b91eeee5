"""The message codecs of ``/v1/control`` without a server: the route's tick decoders and
answer encoders (:mod:`kdqp.service.routes.control`) and the client's encoder
(:mod:`kdqp.control_client`), against the generic helpers they stand in for."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kdqp.control_client import _Protocol, _quat_xyzw
from kdqp.controller import Tick
from kdqp.errors import RequestError
from kdqp.schemas import QUAT_NORM_TOLERANCE
from kdqp.se3 import matrix_to_quat, pose_from, quat_to_matrix
from kdqp.service.routes.control import (
    TARGET_VALUES,
    binary_answer,
    pack_tick,
    parse_binary_tick,
    parse_json_tick,
    poses_from_values,
    speeds_of,
    unpack_answer,
)

RNG = np.random.default_rng(7)


def _ready(kind: str, joints: list[int]) -> str:
    robots = [{"name": f"r{i}", "joints": n, "joint_names": [f"j{k}" for k in range(n)]}
              for i, n in enumerate(joints)]
    return json.dumps({"type": "ready", "kind": kind, "robots": robots, "free_joints": 0})


def _codec(framing: str, kind: str = "carry", joints: tuple[int, ...] = (7, 7)) -> _Protocol:
    codec = _Protocol(framing)
    codec._read_ready(_ready(kind, list(joints)))
    return codec


def _unit_quats(count: int) -> np.ndarray:
    q = RNG.normal(size=(count, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_poses_from_values_equal_pose_from_also_for_nearly_unit_quaternions() -> None:
    quats = _unit_quats(20) * (1.0 + RNG.uniform(-0.9, 0.9, size=(20, 1)) * QUAT_NORM_TOLERANCE)
    positions = RNG.normal(size=(20, 3))
    blocks = np.hstack([positions, quats, RNG.normal(size=(20, 6))])
    assert blocks.shape[1] == TARGET_VALUES
    got = poses_from_values(blocks.ravel().tolist(), 20, False)
    want = np.stack([pose_from(p, o) for p, o in zip(positions, quats, strict=True)])
    assert got.shape == (20, 4, 4) and got.flags.c_contiguous
    assert np.abs(got - want).max() <= 1e-15


@pytest.mark.parametrize(("carry", "count", "field"), [
    (True, 1, "target.pose.quat_xyzw"), (False, 2, "target[1].pose.quat_xyzw")])
def test_poses_from_values_refuse_a_quaternion_off_unit_naming_its_target(
        carry: bool, count: int, field: str) -> None:
    blocks = np.zeros((count, TARGET_VALUES))
    blocks[:, 6] = 1.0
    blocks[-1, 6] = 1.0 + 2 * QUAT_NORM_TOLERANCE
    with pytest.raises(RequestError) as info:
        poses_from_values(blocks.ravel().tolist(), count, carry)
    assert info.value.field == field
    blocks[-1, 6] = 0.0  # a zero quaternion
    with pytest.raises(RequestError):
        poses_from_values(blocks.ravel().tolist(), count, carry)


def test_the_client_quaternion_equals_matrix_to_quat_on_every_branch() -> None:
    rotations = [quat_to_matrix(q) for q in _unit_quats(50)]
    # trace <= 0 with the largest diagonal entry on x, y and z: half turns about each axis
    for axis in np.eye(3):
        rotations.append(2.0 * np.outer(axis, axis) - np.eye(3))
        tilted = quat_to_matrix(np.r_[np.sin(1.5) * axis, np.cos(1.5)])
        rotations.append(tilted)
    for r in rotations:
        got = np.array(_quat_xyzw(r.tolist()))
        want = matrix_to_quat(r)
        assert got[3] >= 0.0 and abs(np.linalg.norm(got) - 1.0) <= 1e-15
        assert np.abs(got - want).max() <= 1e-15


@pytest.mark.parametrize("framing", ["json", "binary"])
def test_a_track_tick_decodes_to_contiguous_float64_arrays(framing: str) -> None:
    """What the compiled tick takes without a copy: one (T, 4, 4) and one (T, 6) array."""
    codec = _codec(framing, "track", (2, 1))
    poses = [pose_from([0.1, 0.2, 0.3], [0.0, 0.0, 0.6, 0.8]), np.eye(4)]
    twists = [np.arange(6.0), -np.arange(6.0)]
    message = codec._encode(np.array([0.1, -0.2, 0.3]), poses, twists, 0.004, None)
    parse = parse_binary_tick if framing == "binary" else parse_json_tick
    given = parse(message, 3, 2, False)
    for array, shape in ((given.poses, (2, 4, 4)), (given.twists, (2, 6)), (given.q, (3,))):
        assert array.shape == shape and array.dtype == np.float64
        assert array.flags.c_contiguous and array.flags.writeable
    assert np.abs(given.poses - np.stack(poses)).max() <= 1e-15
    assert np.array_equal(given.twists, np.stack(twists)) and given.qd_previous is None


def test_a_client_json_tick_with_nan_names_the_field_at_the_route() -> None:
    """The client writes NaN as such (not null), so the route names the value."""
    codec = _codec("json")
    q = np.linspace(0.0, 1.0, 14)
    q[3] = math.nan
    message = codec._encode(q, np.eye(4), None, 0.002, None)
    with pytest.raises(RequestError) as info:
        parse_json_tick(message, 14, 1, True)
    assert info.value.field == "q[3]"
    twist = np.zeros(6)
    twist[2] = math.inf
    message = codec._encode(np.zeros(14), np.eye(4), twist, 0.002, None)
    with pytest.raises(RequestError) as info:
        parse_json_tick(message, 14, 1, True)
    assert info.value.field == "target.twist[2]"


def test_a_json_integer_beyond_float64_names_its_field() -> None:
    doc = json.loads(_codec("json")._encode(np.zeros(14), np.eye(4), None, 0.002, None))
    doc["q"][2] = 10**400
    with pytest.raises(RequestError) as info:
        parse_json_tick(json.dumps(doc), 14, 1, True)
    assert info.value.field == "q[2]" and "float64" in info.value.reason
    doc["q"][2] = True
    with pytest.raises(RequestError) as info:
        parse_json_tick(json.dumps(doc), 14, 1, True)
    assert info.value.field == "q"


def test_a_binary_request_with_qd_previous_round_trips() -> None:
    q, held = RNG.normal(size=14), RNG.normal(size=14)
    position, quat, twist = RNG.normal(size=3), _unit_quats(1)[0], RNG.normal(size=6)
    given = parse_binary_tick(pack_tick(q, [(position, quat, twist)], 0.002, held, seq=77),
                              14, 1, True)
    assert np.array_equal(given.q, q) and np.array_equal(given.qd_previous, held)
    assert np.array_equal(given.twists[0], twist) and given.seq == 77 and given.dt == 0.002
    assert np.abs(given.poses[0] - pose_from(position, quat)).max() <= 1e-15


def test_binary_answers_with_and_without_the_session_index_agree() -> None:
    labels = [f"r{i} j{k}" for i in range(2) for k in range(3)]
    tick = Tick([np.array([0.1, 0.2, -0.3]), np.array([1.0, 2.0, 3.0])], "infeasible",
                "r1 j2: limit", 0.5, None, ["r1 j2", "r0 j0"], 1e-5)
    plain = binary_answer(tick, 9, labels)
    speeds = speeds_of(tick)
    assert speeds == [[0.1, 0.2, -0.3], [1.0, 2.0, 3.0]]
    fast = binary_answer(tick, 9, labels, {label: i for i, label in enumerate(labels)},
                         speeds)
    assert plain == fast
    back, seq = unpack_answer(plain, [3, 3], labels)
    assert seq == 9 and back.active == ["r1 j2", "r0 j0"] and back.status == "infeasible"
    assert back.clearance is None and back.message == "r1 j2: limit"
    assert all(v.flags.writeable for v in back.qd)
    assert np.array_equal(np.concatenate(back.qd), np.concatenate(tick.qd))
    for cut in (10, 30, 40):
        with pytest.raises(ValueError):
            unpack_answer(plain[:cut], [3, 3], labels)


def test_speeds_of_a_tick_with_a_non_finite_speed_are_none() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        tick = Tick([np.array([0.1, 0.2]), np.array([bad])], "ok", "", 0.0, None)
        assert speeds_of(tick) is None
    huge = Tick([np.array([1e308, 1e308])], "ok", "", 0.0, None)  # finite, the sum is not
    assert speeds_of(huge) == [[1e308, 1e308]]


def test_the_client_refuses_a_twist_of_the_wrong_size_and_takes_any_number_type() -> None:
    codec = _codec("binary")
    with pytest.raises(RequestError) as info:
        codec._encode(np.zeros(14), np.eye(4), np.zeros(5), 0.002, None)
    assert info.value.field == "target_twist"
    ints = codec._encode(list(range(14)), np.eye(4).astype(int), [0, 0, 0, 1, 2, 3], 0.002,
                         None)
    given = parse_binary_tick(ints, 14, 1, True)
    assert np.array_equal(given.q, np.arange(14.0)) and np.array_equal(given.poses[0], np.eye(4))
    assert np.array_equal(given.twists[0], [0, 0, 0, 1, 2, 3])


@pytest.mark.parametrize("closure", [None, 2.5e-9])
def test_the_closure_error_travels_in_both_framings(closure: float | None) -> None:
    """``closure_error`` (None for a track task) comes back as sent, binary and JSON."""
    from kdqp.service.routes.control import json_answer

    labels = [f"r{i} j{k}" for i in range(2) for k in range(2)]
    tick = Tick([np.array([0.1, 0.2]), np.array([0.3, 0.4])], "ok", "", 1e-7, 0.02, [],
                1e-5, None, closure)
    back, _ = unpack_answer(binary_answer(tick, 3, labels), [2, 2], labels)
    assert back.closure_error == closure and back.task_error == 1e-7
    assert back.clearance == 0.02 and back.time_s == 1e-5
    doc = json.loads(json_answer(tick, 3))
    assert doc["closure_error"] == closure and doc["task_error"] == 1e-7
    codec = _codec("json", joints=(2, 2))
    codec._seq = 3
    assert codec._decode(json_answer(tick, 3)).closure_error == closure
