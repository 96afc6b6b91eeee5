"""kdqp.plan: the contract, start configurations and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

import kdqp
from kdqp.errors import JointLimitError, KdqpError, RequestError, UnreachableError
from kdqp.paper import paper_request
from kdqp.schemas import PlanRequest, PlanResult


def test_result_document_shapes() -> None:
    res = kdqp.plan(paper_request(dt=0.05))
    assert isinstance(res, PlanResult) and res.status == "ok" and res.failed_step is None
    k = len(res.t)
    assert res.t[0] == 0.0 and res.t[-1] == pytest.approx(2 * math.pi, abs=1e-12)
    for robot in res.robots:
        assert np.asarray(robot.q).shape == (k, 7) and np.asarray(robot.qd).shape == (k, 7)
    # q integrates qd exactly (zero-order hold)
    q = np.asarray(res.robots[0].q)
    qd = np.asarray(res.robots[0].qd)
    assert np.allclose(q[1:], q[:-1] + np.diff(res.t)[:, None] * qd[:-1], atol=1e-12)
    # the JSON round trip keeps everything
    again = PlanResult.model_validate_json(res.model_dump_json())
    assert again.robots[1].q == res.robots[1].q


def test_model_and_dict_requests_agree() -> None:
    doc = paper_request(dt=0.1)
    a = kdqp.plan(doc)
    b = kdqp.plan(PlanRequest.model_validate(doc))
    assert a.robots[0].q == b.robots[0].q


def test_start_is_solved_by_ik_within_limits() -> None:
    res = kdqp.plan(paper_request(dt=0.1))
    assert res.diagnostics.sample_task_error_m[0] <= 1e-9
    assert res.diagnostics.max_joint_limit_violation == 0.0


def test_given_q0_is_used() -> None:
    first = kdqp.plan(paper_request(dt=0.1))
    req = paper_request(dt=0.1)
    for spec, robot in zip(req["robots"], first.robots, strict=True):
        spec["q0"] = robot.q[0]
    again = kdqp.plan(req)
    assert np.allclose(again.robots[0].q[0], first.robots[0].q[0], atol=1e-9)


def test_q0_outside_limits_names_joint_and_bound() -> None:
    req = paper_request(dt=0.1)
    req["robots"][0]["q0"] = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(JointLimitError) as info:
        kdqp.plan(req)
    err = info.value
    assert err.field == "robots[0].q0[2]" and err.joint == 2
    assert err.value == 4.0 and err.bound == pytest.approx(math.pi)


def test_q0_far_from_the_task_is_refused() -> None:
    req = paper_request(dt=0.1)
    req["robots"][1]["q0"] = [0.0] * 7
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == "robots[1].q0"
    assert "from the task start" in info.value.reason


def test_unreachable_start_is_a_clear_error() -> None:
    req = paper_request(dt=0.1)
    for pose in req["task"]["trajectory"]["poses"]:
        pose["position"][0] += 3.0  # 3 m beyond the robots' reach
    with pytest.raises(UnreachableError) as info:
        kdqp.plan(req)
    assert info.value.residual > 0.1 and "left" in info.value.message
    assert info.value.field == "robots[0].q0"


def bad(mutate) -> RequestError:
    req = paper_request(dt=0.1)
    mutate(req)
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    return info.value


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda r: r["robots"][0]["joints"][1].update(axis=[0, 0, 0]), "robots[0].joints[1].axis"),
    (lambda r: r["robots"][0].update(q0=[0.0] * 3), "robots[0].q0"),
    (lambda r: r["robots"][0]["joints"][2].update(lower=1.0, upper=-1.0),
     "robots[0].joints[2].upper"),
    (lambda r: r["robots"][0]["joints"][2].update(max_velocity=-1.0),
     "robots[0].joints[2].max_velocity"),
    (lambda r: r.update(dt=0.0), "dt"),
    (lambda r: r.update(dt=-0.1), "dt"),
    (lambda r: r["task"]["trajectory"]["times"].__setitem__(3, 0.0), "task.trajectory"),
    (lambda r: r["task"]["trajectory"]["poses"][0]["position"].__setitem__(0, float("nan")),
     "task.trajectory.poses[0].position[0]"),
    (lambda r: r["robots"][1]["base"]["position"].__setitem__(2, float("inf")),
     "robots[1].base.position[2]"),
    (lambda r: r["solver"].update(backend="gurobi"), "solver.backend"),
    (lambda r: r["task"]["grasps"][0].update(robot="nobody"), "task.grasps[0].robot"),
    (lambda r: r["task"]["trajectory"]["poses"][2].update(quat_xyzw=[0, 0, 0, 2.0]),
     "task.trajectory.poses[2].quat_xyzw"),
    (lambda r: r.update(dt=1e-9), "dt"),
])
def test_bad_input_names_the_field(mutate, field: str) -> None:
    err = bad(mutate)
    assert isinstance(err, KdqpError)
    assert err.field == field, err.message
    assert err.message.startswith(field)


def test_nearly_unit_quaternion_is_normalised() -> None:
    req = paper_request(dt=0.1)
    for pose in req["task"]["trajectory"]["poses"]:
        pose["quat_xyzw"] = [0.0, 0.0, 0.0, 1.0004]
    assert kdqp.plan(req).status == "ok"


def test_errors_serialise_with_type_message_field() -> None:
    err = bad(lambda r: r.update(dt=0.0))
    doc = err.to_dict()
    assert doc["type"] == "RequestError" and doc["field"] == "dt" and "dt" in doc["message"]
