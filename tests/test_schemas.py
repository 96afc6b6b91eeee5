"""Unit tests of :mod:`kdqp.schemas`: request validation names the offending field."""

from __future__ import annotations

import copy
import json
import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from kdqp import bounds
from kdqp.errors import ECHO_LIMIT, KdqpError, RequestError, abbreviate
from kdqp.paper import paper_request
from kdqp.schemas import (
    QUAT_NORM_TOLERANCE,
    PlanRequest,
    Pose,
    RobotSpec,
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


@pytest.mark.parametrize(("field", "change"), [
    ("dt", lambda r: r.update(dt=True)),
    ("dt", lambda r: r.update(dt="0.01")),
    ("solver.corrector_iterations", lambda r: r["solver"].update(corrector_iterations=True)),
    ("solver.corrector_iterations", lambda r: r["solver"].update(corrector_iterations="1")),
    ("solver.corrector_iterations", lambda r: r["solver"].update(corrector_iterations=1.0)),
    ("solver.feedback_gain", lambda r: r["solver"].update(feedback_gain="1.0")),
    ("solver.second_order", lambda r: r["solver"].update(second_order=1)),
    ("solver.relax", lambda r: r["solver"].update(relax="true")),
    ("collision.enabled", lambda r: r.update(collision={"enabled": 0})),
    ("robots[0].joints[1].lower", lambda r: r["robots"][0]["joints"][1].update(lower=False)),
    ("task.trajectory.times[1]",
     lambda r: r["task"]["trajectory"]["times"].__setitem__(1, "0.1")),
    ("robots[1].base.position[2]",
     lambda r: r["robots"][1]["base"]["position"].__setitem__(2, True)),
])
def test_no_coercion_from_booleans_or_strings(field, change):
    """Issue 15: ``dt: true`` was read as 1 and ``"1.0"`` as 1.0."""
    err = error_of(change)
    assert err.field == field
    assert "valid" in err.reason


def test_integers_and_numpy_scalars_are_numbers():
    doc = mutated(lambda r: r.update(dt=1))
    doc["task"]["trajectory"]["times"] = [float(t) * 2 for t in doc["task"]["trajectory"]["times"]]
    req = PlanRequest.model_validate_json(json.dumps(doc))
    assert req.dt == 1.0 and isinstance(req.dt, float)
    req = parse_request(mutated(lambda r: (r.update(dt=np.float64(0.02)),
                                           r["solver"].update(corrector_iterations=np.int64(2)),
                                           r["robots"][0]["base"].update(
                                               position=list(np.array([0.1, 0.2, 0.3]))))))
    assert req.dt == 0.02 and req.solver.corrector_iterations == 2
    assert type(req.solver.corrector_iterations) is int
    assert req.robots[0].base.position == pytest.approx([0.1, 0.2, 0.3])


@pytest.mark.parametrize(("field", "change"), [
    ("dt", lambda r: r.update(dt=1e308)),
    ("dt", lambda r: r.update(dt=bounds.MIN_DT / 2)),
    ("dt", lambda r: r.update(dt=bounds.MAX_DT * 2)),
    ("robots[0].base.position[0]",
     lambda r: r["robots"][0]["base"]["position"].__setitem__(0, 2 * bounds.MAX_COORDINATE)),
    ("robots[1].joints[2].point[1]",
     lambda r: r["robots"][1]["joints"][2]["point"].__setitem__(1, -1e200)),
    ("robots[0].joints[0].axis[2]",
     lambda r: r["robots"][0]["joints"][0]["axis"].__setitem__(2, 1e200)),
    ("robots[0].joints[3].lower", lambda r: r["robots"][0]["joints"][3].update(lower=-1e300)),
    ("robots[0].joints[3].max_velocity",
     lambda r: r["robots"][0]["joints"][3].update(max_velocity=1e-300)),
    ("robots[0].joints[3].pitch",
     lambda r: r["robots"][0]["joints"][3].update(type="helical", pitch=1e10)),
    ("robots[0].q0[1]", lambda r: r["robots"][0].update(q0=[0.0, 1e300] + [0.0] * 5)),
    ("robots[0].weights[0]", lambda r: r["robots"][0].update(weights=[1e-300] + [1.0] * 6)),
    ("task.trajectory.times[3]",
     lambda r: r["task"]["trajectory"]["times"].__setitem__(3, 1e300)),
    ("task.grasps[0].tool_in_object.position[0]",
     lambda r: r["task"]["grasps"][0]["tool_in_object"]["position"].__setitem__(0, 1e9)),
    ("solver.damping", lambda r: r["solver"].update(damping=1e300)),
    ("solver.sample_tolerance", lambda r: r["solver"].update(sample_tolerance=5e-324)),
    ("solver.slack_weight", lambda r: r["solver"].update(slack_weight=1e300)),
    ("solver.joint_centering_weight",
     lambda r: r["solver"].update(joint_centering_weight=1e300)),
    ("collision.influence_distance", lambda r: r.update(collision={"influence_distance": 1e200})),
    ("collision.gain", lambda r: r.update(collision={"gain": 1e-300})),
    ("obstacles[0].shape.radius", lambda r: r.update(obstacles=[{
        "name": "c", "shape": {"type": "cylinder", "radius": 1e160, "length": 1.0}}])),
    ("obstacles[0].shape.size[0]", lambda r: r.update(obstacles=[{
        "name": "b", "shape": {"type": "box", "size": [1e155, 1.0, 1.0]}}])),
    ("obstacles[0].shape.vertices[3][1]", lambda r: r.update(obstacles=[{
        "name": "m", "shape": {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0],
                                                            [0, 1e9, 1]]}}])),
])
def test_numbers_out_of_bounds_name_the_field(field, change):
    """Issue 15: finite values past physical bounds overflowed or crashed fcl."""
    err = error_of(change)
    assert err.field == field
    assert "should be" in err.reason  # pydantic's range message, without the value


def test_waypoints_closer_than_the_smallest_interval():
    err = error_of(lambda r: r["task"]["trajectory"]["times"].__setitem__(
        1, r["task"]["trajectory"]["times"][0] + bounds.MIN_WAYPOINT_INTERVAL / 2))
    assert err.field == "task.trajectory" and "at least" in err.reason
    # Float error in times such as k * 1e-4 is tolerated.
    times = [k * bounds.MIN_WAYPOINT_INTERVAL for k in range(64)]
    assert min(np.diff(times)) < bounds.MIN_WAYPOINT_INTERVAL
    parse_request(mutated(lambda r: r["task"]["trajectory"].update(times=times)))


def test_the_bounds_admit_the_shipped_examples():
    import kdqp.scenes as scenes
    from kdqp.models import iiwa7, panda

    for doc in (paper_request(), paper_request(method="pinv", damping=0.1),
                scenes.scene_request("qp", scenes.bench_obstacles())):
        parse_request(doc)
    for robot in (panda("p"), iiwa7("i")):
        assert robot.links and RobotSpec.model_validate(robot.model_dump()) == robot


@pytest.mark.parametrize("change", [
    lambda r: r.update({"k" * 1_000_000: 1}),
    lambda r: r["solver"].update(backend="b" * 3_900_000),
    lambda r: r["task"].update(kind="x" * 1_000_000),
    lambda r: r["robots"][0].update(name="n" * 1_000_000),
    lambda r: r["robots"][0]["joints"][0].update(type="t" * 1_000_000),
])
def test_errors_never_echo_long_input(change):
    """Issue 15: a 1 MB unknown key came back twice, a 3.9 MB backend whole."""
    err = error_of(change)
    assert len(err.message) <= 2 * ECHO_LIMIT + 120
    assert len(err.field or "") <= ECHO_LIMIT + 40
    longest = max(len(m.group(0)) for m in re.finditer(r"(.)\1*", err.message))
    assert longest < ECHO_LIMIT  # the input's filler, cut to ECHO_LIMIT - 1 characters


def test_abbreviate_and_field_path_of_long_keys():
    assert abbreviate("short") == "short"
    long = abbreviate("x" * 10**6)
    assert long.startswith("x" * (ECHO_LIMIT - 1) + "…") and "1000000 characters" in long
    assert len(field_path(("robots", 0, "y" * 10**5))) < ECHO_LIMIT + 40
