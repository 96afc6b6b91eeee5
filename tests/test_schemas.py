"""Unit tests of :mod:`kdqp.schemas`: request validation names the offending field."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from kdqp.errors import KdqpError, RequestError
from kdqp.paper import paper_request
from kdqp.schemas import (
    QUAT_NORM_TOLERANCE,
    PlanRequest,
    Pose,
    field_path,
    parse_request,
)
from kdqp.se3 import pose_from

BASE = paper_request()


def mutated(change: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    doc = copy.deepcopy(BASE)
    change(doc)
    return doc


def error_of(change: Callable[[dict[str, Any]], None]) -> RequestError:
    with pytest.raises(RequestError) as info:
        parse_request(mutated(change))
    err = info.value
    assert isinstance(err, KdqpError) and isinstance(err, ValueError)
    assert err.to_dict() == {"type": "RequestError", "message": err.message, "field": err.field}
    assert str(err).startswith(f"{err.field}: ")
    return err


def test_the_paper_request_is_valid_and_untouched():
    before = copy.deepcopy(BASE)
    req = parse_request(copy.deepcopy(BASE))
    assert isinstance(req, PlanRequest)
    assert before == BASE
    assert [r.name for r in req.robots] == ["left", "right"]
    assert len(req.robots[0].joints) == 7
    assert req.task.kind == "carry"
    assert req.dt == BASE["dt"]
    assert parse_request(req) is req


def test_not_a_document():
    with pytest.raises(RequestError) as info:
        parse_request([1, 2])  # type: ignore[arg-type]
    assert info.value.field == "request"


def test_zero_axis():
    err = error_of(lambda r: r["robots"][0]["joints"][1].update(axis=[0.0, 0.0, 0.0]))
    assert err.field == "robots[0].joints[1].axis"
    assert "zero" in err.reason


def test_axis_of_wrong_length():
    err = error_of(lambda r: r["robots"][1]["joints"][4].update(axis=[1.0, 0.0]))
    assert err.field == "robots[1].joints[4].axis"


def test_lower_above_upper():
    err = error_of(lambda r: r["robots"][0]["joints"][2].update(lower=1.0, upper=-1.0))
    # The model-level check names the joint (or one of its two limits).
    assert err.field in {"robots[0].joints[2]", "robots[0].joints[2].lower",
                         "robots[0].joints[2].upper"}
    assert "lower" in err.reason and "upper" in err.reason
    # Equal limits are allowed (a locked joint).
    parse_request(mutated(lambda r: r["robots"][0]["joints"][2].update(lower=0.3, upper=0.3)))


@pytest.mark.parametrize("value", [-1.0, 0.0])
def test_non_positive_max_velocity(value):
    err = error_of(lambda r: r["robots"][1]["joints"][3].update(max_velocity=value))
    assert err.field == "robots[1].joints[3].max_velocity"


@pytest.mark.parametrize("value", [0.0, -0.01])
def test_non_positive_dt(value):
    assert error_of(lambda r: r.update(dt=value)).field == "dt"


@pytest.mark.parametrize("i", [1, 5])
def test_non_increasing_times(i):
    def change(r):
        times = r["task"]["trajectory"]["times"]
        times[i] = times[i - 1]

    err = error_of(change)
    assert err.field == "task.trajectory"
    assert "increase" in err.reason and f"times[{i}]" in err.reason


def test_decreasing_times():
    def change(r):
        times = r["task"]["trajectory"]["times"]
        times[3], times[4] = times[4], times[3]

    assert error_of(change).field == "task.trajectory"


def test_times_and_poses_of_different_lengths():
    err = error_of(lambda r: r["task"]["trajectory"]["poses"].pop())
    assert err.field == "task.trajectory"


NON_FINITE_CASES = [
    ("task.trajectory.poses[3].position[1]",
     lambda r, v: r["task"]["trajectory"]["poses"][3]["position"].__setitem__(1, v)),
    ("robots[0].base.position[0]",
     lambda r, v: r["robots"][0]["base"]["position"].__setitem__(0, v)),
    ("task.trajectory.times[2]", lambda r, v: r["task"]["trajectory"]["times"].__setitem__(2, v)),
    ("robots[0].joints[1].max_velocity",
     lambda r, v: r["robots"][0]["joints"][1].update(max_velocity=v)),
    ("robots[0].joints[1].lower", lambda r, v: r["robots"][0]["joints"][1].update(lower=v)),
    ("robots[1].joints[6].upper", lambda r, v: r["robots"][1]["joints"][6].update(upper=v)),
    ("robots[1].joints[2].point[0]",
     lambda r, v: r["robots"][1]["joints"][2]["point"].__setitem__(0, v)),
    ("robots[0].tool.position[2]",
     lambda r, v: r["robots"][0]["tool"]["position"].__setitem__(2, v)),
    ("task.grasps[1].tool_in_object.position[0]",
     lambda r, v: r["task"]["grasps"][1]["tool_in_object"]["position"].__setitem__(0, v)),
    ("dt", lambda r, v: r.update(dt=v)),
]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("field", "change"), NON_FINITE_CASES,
                         ids=[c[0] for c in NON_FINITE_CASES])
def test_non_finite_numbers(field, change, value):
    err = error_of(lambda r: change(r, value))
    assert err.field == field
    assert "finite" in err.reason


def test_non_finite_quaternion():
    err = error_of(lambda r: r["robots"][1]["base"].update(quat_xyzw=[0.0, 0.0, math.nan, 1.0]))
    assert err.field.startswith("robots[1].base.quat_xyzw")


@pytest.mark.parametrize("scale", [1.0 + 2 * QUAT_NORM_TOLERANCE, 1.0 - 2 * QUAT_NORM_TOLERANCE,
                                   1.1, 0.5])
def test_non_unit_quaternion_beyond_tolerance(scale):
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q = list(scale * q / np.linalg.norm(q))
    err = error_of(lambda r: r["task"]["trajectory"]["poses"][2].update(quat_xyzw=q))
    assert err.field == "task.trajectory.poses[2].quat_xyzw"
    assert "norm" in err.reason


def test_zero_quaternion():
    err = error_of(lambda r: r["task"]["grasps"][0]["tool_in_object"].update(
        quat_xyzw=[0.0, 0.0, 0.0, 0.0]))
    assert err.field == "task.grasps[0].tool_in_object.quat_xyzw"


@pytest.mark.parametrize("scale", [1.0 + 0.5 * QUAT_NORM_TOLERANCE,
                                   1.0 - 0.9 * QUAT_NORM_TOLERANCE])
def test_quaternion_within_tolerance_is_normalised(scale):
    unit = np.array([0.1, -0.2, 0.3, 0.9]) / np.linalg.norm([0.1, -0.2, 0.3, 0.9])
    req = parse_request(mutated(
        lambda r: r["task"]["trajectory"]["poses"][2].update(quat_xyzw=list(scale * unit))))
    got = np.array(req.task.trajectory.poses[2].quat_xyzw)
    np.testing.assert_allclose(got, unit, atol=1e-15)
    assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-15)
    m = req.task.trajectory.poses[2].matrix()
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-14)


def test_unknown_task_kind():
    err = error_of(lambda r: r["task"].update(kind="juggle"))
    assert err.field == "task"
    assert "juggle" in err.reason


def test_unknown_joint_type_and_chain_type():
    assert error_of(lambda r: r["robots"][0]["joints"][0].update(type="spherical")).field \
        == "robots[0].joints[0].type"
    assert error_of(lambda r: r["task"]["virtual_chain"].update(type="4P2R")).field \
        == "task.virtual_chain.type"


@pytest.mark.parametrize(("field", "change"), [
    ("colour", lambda r: r.update(colour="red")),
    ("robots[0].colour", lambda r: r["robots"][0].update(colour="red")),
    ("robots[1].joints[0].gear", lambda r: r["robots"][1]["joints"][0].update(gear=2)),
    ("task.speed", lambda r: r["task"].update(speed=1)),
    ("task.trajectory.poses[0].euler",
     lambda r: r["task"]["trajectory"]["poses"][0].update(euler=[0, 0, 0])),
    ("solver.tolerance", lambda r: r["solver"].update(tolerance=1e-9)),
])
def test_extra_fields_are_rejected(field, change):
    err = error_of(change)
    assert err.field == field
    assert "Extra" in err.reason or "extra" in err.reason


def test_pitch_only_on_helical_joints():
    err = error_of(lambda r: r["robots"][0]["joints"][1].update(pitch=0.1))
    assert err.field.startswith("robots[0].joints[1]")
    parse_request(mutated(lambda r: r["robots"][0]["joints"][1].update(type="helical",
                                                                        pitch=0.1)))


def test_duplicate_robot_names():
    err = error_of(lambda r: r["robots"][1].update(name="left"))
    assert "unique" in err.reason


def test_q0_of_the_wrong_length():
    err = error_of(lambda r: r["robots"][0].update(q0=[0.0] * 6))
    assert err.field == "robots[0].q0"
    assert "6 values for 7 joints" in err.reason


def test_field_path():
    assert field_path(("robots", 0, "joints", 1, "axis")) == "robots[0].joints[1].axis"
    assert field_path(("task", "carry", "trajectory", "poses", 2)) == "task.trajectory.poses[2]"
    assert field_path(()) == "request"


def test_pose_document_matrix_round_trip():
    q = [0.0, 0.0, math.sin(0.3), math.cos(0.3)]
    pose = Pose(position=[1.0, 2.0, 3.0], quat_xyzw=q)
    np.testing.assert_allclose(pose.matrix(), pose_from([1, 2, 3], q), atol=1e-15)
    back = Pose.from_matrix(pose.matrix())
    np.testing.assert_allclose(back.position, [1, 2, 3])
    np.testing.assert_allclose(back.quat_xyzw, q, atol=1e-15)
    assert Pose().matrix().tolist() == np.eye(4).tolist()


def test_result_arrays_are_numpy_copies_of_the_lists() -> None:
    import kdqp
    from kdqp.schemas import PlanResult

    result = kdqp.plan(paper_request(dt=0.1))
    arrays = result.arrays()
    assert isinstance(arrays.t, np.ndarray) and arrays.t.dtype == float
    for lists, arr in zip(result.robots, arrays.robots, strict=True):
        assert arr.name == lists.name
        for field in ("q", "qd"):
            value = getattr(arr, field)
            assert isinstance(value, np.ndarray) and value.dtype == float
            assert value.shape == (len(result.t), len(getattr(lists, field)[0]))
            np.testing.assert_array_equal(value, np.asarray(getattr(lists, field)))
    # The array form serialises to the same document as the list form.
    again = PlanResult.model_validate_json(arrays.model_dump_json())
    assert again.model_dump() == result.model_dump()
