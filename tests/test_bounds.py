"""Every number of a request, fuzzed with extremes: a RequestError naming it, or a plan.

Issue 15: finite values that passed validation overflowed (``dt = 1e308``: IndexError;
``influence_distance = 1e200``, ``damping = 1e300``: OverflowError) or crashed python-fcl
(sizes from 1e155: segfault). With the bounds of :mod:`kdqp.bounds`, every numeric leaf
of two requests that use every field (a 7-joint arm with revolute, prismatic and helical
joints, every shape type on links and obstacles, every solver and collision setting; and
the paper's dual carry with object shapes) is set in turn to ±1e308, ±1e-308, 5e-324, 0,
−1 and to each bound of :mod:`kdqp.bounds`. Each value either gives a
:class:`~kdqp.errors.RequestError` naming that field (or the object holding it), or passes
validation and then plans in a worker process with a finite result or a
:class:`~kdqp.errors.KdqpError` (unreachable start, joint limits): never another
exception, a NaN or a crash. With timing ``scaled`` the fields are validated only: a
retimed plan at the extreme limits is long (minutes; the sample-count limit caps it).
"""

from __future__ import annotations

import copy
import json
import math
import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import pytest

import kdqp
from kdqp import bounds
from kdqp.errors import KdqpError, RequestError
from kdqp.paper import paper_request
from kdqp.scenes import roboturb_links
from kdqp.schemas import PlanResult, parse_request

#: The issue's extremes, for float leaves.
EXTREMES = [1e308, -1e308, 1e-308, -1e-308, 5e-324, 0.0, -1.0]
#: Every bound of kdqp.bounds, both signs: the values at the edge of what passes.
PROBES = sorted({s * float(v) for v in vars(bounds).values()
                 if isinstance(v, (int, float)) and not isinstance(v, bool) for s in (1, -1)})
#: Extremes for integer leaves (a float there is refused by the strict type).
INT_EXTREMES = [10**30, -(10**30), 2**63, -2, -1, 0, 1, 10**4]
#: Plans longer than this many samples are not run here (the sample-count limit caps
#: them; ``test_smallest_step_and_largest_times`` plans at those bounds).
MAX_FUZZ_SAMPLES = 400
#: Cases per worker task.
BATCH = 40

MESH = [[-0.02, -0.02, -0.02], [0.02, -0.02, -0.02], [0.0, 0.03, -0.02],
        [0.0, 0.0, 0.03]]


def _arm() -> dict[str, Any]:
    """A 7-joint arm along x (revolute, prismatic and helical joints) with every shape."""
    z, y, x = [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]
    joints = [
        {"type": "revolute", "axis": z, "point": [0.0, 0.0, 0.0], "lower": -2.5, "upper": 2.5,
         "max_velocity": 2.0, "name": "a1"},
        {"type": "revolute", "axis": y, "point": [0.0, 0.0, 0.3], "lower": -2.0, "upper": 2.0,
         "max_velocity": 2.0, "name": "a2"},
        {"type": "prismatic", "axis": x, "point": [0.1, 0.0, 0.3], "lower": -0.1,
         "upper": 0.2, "max_velocity": 0.5, "name": "a3"},
        {"type": "helical", "axis": x, "point": [0.3, 0.0, 0.3], "pitch": 0.01, "lower": -3.0,
         "upper": 3.0, "max_velocity": 3.0, "name": "a4"},
        {"type": "revolute", "axis": z, "point": [0.4, 0.0, 0.3], "lower": -2.5,
         "upper": 2.5, "max_velocity": 2.0, "name": "a5"},
        {"type": "revolute", "axis": y, "point": [0.5, 0.0, 0.3], "lower": -2.0, "upper": 2.0,
         "max_velocity": 2.0, "name": "a6"},
        {"type": "revolute", "axis": x, "point": [0.6, 0.0, 0.3], "lower": -3.0, "upper": 3.0,
         "max_velocity": 3.0, "name": "a7"},
    ]
    shapes = [{"type": "sphere", "radius": 0.05},
              {"type": "capsule", "radius": 0.03, "length": 0.2},
              {"type": "cylinder", "radius": 0.03, "length": 0.1},
              {"type": "box", "size": [0.05, 0.04, 0.03]},
              {"type": "mesh", "vertices": MESH, "faces": [[0, 1, 2], [0, 1, 3], [1, 2, 3],
                                                            [0, 2, 3]]}]
    links = [{"name": f"s{i}", "after_joint": [0, 1, 3, 5, 6][i], "shape": shape,
              "pose": {"position": [[0.0, 0.0, 0.15], [0.0, 0.0, 0.3], [0.3, 0.0, 0.3],
                                    [0.5, 0.0, 0.3], [0.65, 0.0, 0.3]][i],
                       "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}}
             for i, shape in enumerate(shapes)]
    for joint in joints:
        joint |= {"max_acceleration": 500.0, "max_jerk": 1e6}
    return {"name": "arm", "base": {"position": [0.0, 0.0, 0.0], "quat_xyzw": [0, 0, 0, 1]},
            "joints": joints, "tool": {"position": [0.7, 0.0, 0.3], "quat_xyzw": [0, 0, 0, 1]},
            "q0": None, "weights": [1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 0.5], "links": links,
            "ik": {"seed": [0.0, 0.1, 0.0, 0.0, 0.0, -0.1, 0.0], "attempts": 4,
                   "prefer": "seed"}}


def _obstacles() -> list[dict[str, Any]]:
    shapes = [{"type": "box", "size": [0.1, 0.1, 0.1]}, {"type": "sphere", "radius": 0.05},
              {"type": "cylinder", "radius": 0.05, "length": 0.2},
              {"type": "capsule", "radius": 0.04, "length": 0.1},
              {"type": "mesh", "vertices": MESH}]
    return [{"name": f"o{i}", "shape": shape,
             "pose": {"position": [0.2 * i - 0.2, 0.45, 0.2], "quat_xyzw": [0, 0, 0, 1]}}
            for i, shape in enumerate(shapes)]


def _settings(method: str) -> dict[str, Any]:
    return {
        "solver": {"method": method, "backend": "daqp", "damping": 0.01, "feedback_gain": 0.9,
                   "second_order": True, "corrector_iterations": 1, "sample_tolerance": 1e-6,
                   "position_limit_gain": 0.9, "joint_centering_weight": 0.01,
                   "manipulability_weight": 0.001, "relax": True, "slack_weight": 1e5,
                   "equality_tolerance": 1e-8},
        "collision": {"enabled": True, "safety_distance": 0.01, "influence_distance": 0.4,
                      "gain": 0.5, "repulsion_weight": 0.1},
    }


def _with_start(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with every robot's ``q0`` set to the start its plan finds (no IK per case)."""
    result = kdqp.plan(doc)
    assert result.status == "ok", result.message
    out = json.loads(json.dumps(doc))  # no shared lists: each leaf is mutated alone
    for spec, traj in zip(out["robots"], result.robots, strict=True):
        spec["q0"] = [float(v) for v in traj.q[0]]
    return out


def track_request(method: str = "qp") -> dict[str, Any]:
    """The arm's tool moving 2 mm in 20 ms past five obstacles, every setting given."""
    poses = [{"position": [0.66, 0.05 + 0.001 * k, 0.32], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}
             for k in range(3)]
    doc = {"robots": [_arm()],
           "task": {"kind": "track", "tools": [{
               "robot": "arm", "trajectory": {"times": [0.0, 0.01, 0.02], "poses": poses,
                                              "boundary": "clamped"},
               "virtual_chain": {"type": "3P3R", "free": []}}],
                    "timing": "given", "max_object_speed": {"linear": 1.0, "angular": 2.0}},
           "dt": 0.005, "space": "spatial", "obstacles": _obstacles(), **_settings(method)}
    return doc


def carry_request() -> dict[str, Any]:
    """The paper's dual carry: 0.5 mm in 20 ms from rest to rest, capsules on every
    link, shapes on the object."""
    doc = paper_request(dt=0.005)
    trajectory = doc["task"]["trajectory"]
    trajectory["times"] = [0.0, 0.01, 0.02]
    first = trajectory["poses"][0]
    trajectory["poses"] = [{"position": [first["position"][0] + 0.00025 * k,
                                         *first["position"][1:]],
                            "quat_xyzw": first["quat_xyzw"]} for k in range(3)]
    trajectory["boundary"] = "clamped"
    for robot in doc["robots"]:
        robot["links"] = roboturb_links()
    doc["task"]["object_links"] = [
        {"name": "part", "after_joint": -1, "shape": {"type": "box", "size": [0.3, 0.1, 0.05]},
         "pose": {"position": [0.0, 0.0, 0.05], "quat_xyzw": [0, 0, 0, 1]}},
        {"name": "handle", "after_joint": -1, "shape": {"type": "mesh", "vertices": MESH}}]
    doc["obstacles"] = [{"name": "pillar", "shape": {"type": "box", "size": [0.06, 0.06, 0.6]},
                         "pose": {"position": [0.61, -0.43, 0.0], "quat_xyzw": [0, 0, 0, 1]}}]
    doc |= _settings("qp")
    doc["collision"] |= {"ignore": [["object", "left"], ["object", "right"]]}
    return _with_start(doc)


def numeric_leaves(doc: Any, path: str = "") -> Iterator[tuple[str, Any, Any, Any]]:
    """``(field path, container, key, value)`` of every number (not bool) in ``doc``."""
    if isinstance(doc, dict):
        items: Any = [(f"{path}.{k}" if path else str(k), k, v) for k, v in doc.items()]
    elif isinstance(doc, list):
        items = [(f"{path}[{k}]", k, v) for k, v in enumerate(doc)]
    else:
        return
    for where, key, value in items:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            yield where, doc, key, value
        else:
            yield from numeric_leaves(value, where)


def _names_the_field(err: RequestError, where: str) -> bool:
    """``err`` names ``where``, an object holding it, or (``lower`` above ``upper``) the
    other limit of the same joint."""
    field = err.field or ""
    if where.endswith(".lower") and field == where[:-len("lower")] + "upper":
        return "exceeds upper" in err.reason
    return field == where or where.startswith(field + ".") or where.startswith(field + "[")


def _sample_count(req: Any) -> float:
    spans = ([req.task.trajectory.times] if req.task.kind == "carry"
             else [t.trajectory.times for t in req.task.tools])
    return max(ts[-1] - ts[0] for ts in spans) / req.dt + 1.0


def _mutated(doc: dict[str, Any], where: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    for path, container, key, _ in numeric_leaves(out):
        if path == where:
            container[key] = value
    return out


def _to_plan(accepted: list[Any]) -> list[Any]:
    """The accepted values worth a plan: the issue's extremes (−1e-308 is validated only:
    it plans like 5e-324) and the ends of the range."""
    if not accepted:
        return []
    ends = {min(accepted), max(accepted)}
    picked = {v for v in accepted if v in EXTREMES or v in INT_EXTREMES} - {-1e-308}
    return sorted(picked | ends)


def _cases(name: str, doc: dict[str, Any], only: tuple[str, ...] = ("",), skip: str = "-",
           plan: tuple[str, ...] = ("",),
           ) -> tuple[list[tuple[str, str, Any, dict[str, Any]]], list[str]]:
    """Mutated requests that pass validation (to plan) and the validation failures.

    Every leaf under ``only`` and not under ``skip`` is validated at every value; those
    under ``plan`` are planned at the values :func:`_to_plan` picks among those that
    pass.
    """
    plans, failures = [], []
    for where, container, key, value in list(numeric_leaves(doc)):
        if not where.startswith(only) or where.startswith(skip):
            continue
        accepted = []
        for new in INT_EXTREMES if isinstance(value, int) else EXTREMES + PROBES:
            container[key] = new  # parse_request does not keep or change its input
            try:
                req = parse_request(doc)
            except RequestError as err:
                if not _names_the_field(err, where):
                    failures.append(f"{name}: {where} = {new!r} blamed {err.field}: {err}")
                elif len(err.message) > 400:
                    failures.append(f"{name}: {where} = {new!r}: message of "
                                    f"{len(err.message)} characters")
                continue
            finally:
                container[key] = value
            if _sample_count(req) <= MAX_FUZZ_SAMPLES:
                accepted.append(new)
        if where.startswith(plan) and not _other_vertex(where):
            plans += [(name, where, v, _without_cylinders(_mutated(doc, where, v)))
                      for v in _to_plan(accepted)]
    return plans, failures


def _other_vertex(where: str) -> bool:
    """Whether ``where`` is a mesh vertex other than the second (planned for one only)."""
    return ".vertices[" in where and ".vertices[1][" not in where


def _without_cylinders(doc: Any) -> Any:
    """``doc`` with every cylinder turned into a capsule of the same size fields.

    python-fcl's signed distance (the cylinder path) takes seconds to minutes a query
    on deep penetrations (a 10 m sphere around a cylinder: 240 s), which the extreme
    sizes create; that is not what this test looks for. Cylinder sizes are validated
    here like every field, and ``tests/collision/test_geometry.py`` queries fcl at the
    size bounds.
    """
    if isinstance(doc, dict):
        out = {k: _without_cylinders(v) for k, v in doc.items()}
        if out.get("type") == "cylinder":
            out["type"] = "capsule"
        return out
    if isinstance(doc, list):
        return [_without_cylinders(v) for v in doc]
    return doc


def _finite(result: PlanResult) -> bool:
    numbers = [*result.t, *(v for r in result.robots for row in [*r.q, *r.qd] for v in row)]
    d = result.diagnostics.model_dump()
    numbers += [v for v in d.values() if isinstance(v, float)]
    return all(math.isfinite(v) for v in numbers)


def _plan_batch(cases: list[tuple[str, str, Any, dict[str, Any]]]) -> list[str]:
    """Plan each case; the failures (an exception other than KdqpError, or NaN)."""
    problems = []
    for name, where, value, doc in cases:
        try:
            result = kdqp.plan(doc)
        except KdqpError:
            continue
        except Exception as exc:  # the bug this test looks for
            problems.append(f"{name}: {where} = {value!r}: {type(exc).__name__}: "
                            f"{str(exc)[:200]}")
            continue
        if not _finite(result):
            problems.append(f"{name}: {where} = {value!r}: non-finite result")
    return problems


@pytest.fixture(scope="module")
def requests_to_fuzz() -> dict[str, dict[str, Any]]:
    track = _with_start(track_request())
    pinv = copy.deepcopy(track)
    pinv["solver"]["method"] = "pinv"
    timed = copy.deepcopy(track)
    timed["task"]["timing"] = "scaled"
    return {"track": track, "carry": carry_request(), "pinv": pinv, "timed": timed}


def test_the_fuzzed_requests_use_every_numeric_field(
        requests_to_fuzz: dict[str, dict[str, Any]]) -> None:
    """Every number field of the schema appears in the fuzzed requests."""
    seen = {_generic(where) for doc in requests_to_fuzz.values()
            for where, *_ in numeric_leaves(doc)}
    expected = {"robots[].base.position[]", "robots[].base.quat_xyzw[]",
                "robots[].joints[].axis[]", "robots[].joints[].point[]",
                "robots[].joints[].pitch", "robots[].joints[].lower",
                "robots[].joints[].upper", "robots[].joints[].max_velocity",
                "robots[].tool.position[]", "robots[].tool.quat_xyzw[]", "robots[].q0[]",
                "robots[].weights[]", "robots[].links[].after_joint",
                "robots[].links[].shape.radius", "robots[].links[].shape.length",
                "robots[].links[].shape.size[]", "robots[].links[].shape.vertices[][]",
                "robots[].links[].shape.faces[][]", "robots[].links[].pose.position[]",
                "task.trajectory.times[]", "task.trajectory.poses[].position[]",
                "task.grasps[].tool_in_object.position[]", "task.object_links[].after_joint",
                "task.object_links[].shape.size[]", "task.object_links[].shape.vertices[][]",
                "task.object_links[].pose.position[]", "task.tools[].trajectory.times[]",
                "task.tools[].trajectory.poses[].position[]", "dt",
                "solver.damping", "solver.feedback_gain", "solver.corrector_iterations",
                "solver.sample_tolerance", "solver.position_limit_gain",
                "solver.joint_centering_weight", "solver.manipulability_weight",
                "solver.slack_weight", "solver.equality_tolerance",
                "obstacles[].shape.radius", "obstacles[].shape.length",
                "obstacles[].shape.size[]", "obstacles[].shape.vertices[][]",
                "obstacles[].pose.position[]", "obstacles[].pose.quat_xyzw[]",
                "collision.safety_distance", "collision.influence_distance",
                "collision.gain", "collision.repulsion_weight",
                "robots[].joints[].max_acceleration", "robots[].joints[].max_jerk",
                "task.max_object_speed.linear", "task.max_object_speed.angular",
                "robots[].ik.seed[]", "robots[].ik.attempts"}
    assert expected <= seen, expected - seen


def _generic(where: str) -> str:
    import re

    return re.sub(r"\[\d+\]", "[]", where)


def test_every_numeric_field_at_extremes(requests_to_fuzz: dict[str, dict[str, Any]]) -> None:
    plans: list[tuple[str, str, Any, dict[str, Any]]] = []
    failures: list[str] = []
    for name, doc in requests_to_fuzz.items():
        if name == "pinv":  # only the solver settings differ from "track"
            got, bad = _cases(name, doc, only=("solver", "dt"))
        elif name == "timed":  # validated only: retimed plans at the extremes are long
            got, bad = _cases(name, doc, only=("task", "robots[0].joints"), plan=())
        elif name == "carry":  # the second robot and the joints are alike in "track"
            got, bad = _cases(name, doc, skip="robots[1]",
                              plan=("task", "robots[0].q0", "obstacles", "collision"))
        else:
            got, bad = _cases(name, doc)
        plans += got
        failures += bad
    assert not failures, "\n".join(failures[:20])
    assert len(plans) > 100  # the in-bounds extremes (0, 5e-324, bounds) do plan
    batches = [plans[i:i + BATCH] for i in range(0, len(plans), BATCH)]
    problems: list[str] = []
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
        futures = [pool.submit(_plan_batch, batch) for batch in batches]
        for batch, future in zip(batches, futures, strict=True):
            try:
                problems += future.result(timeout=300)
            except BrokenProcessPool:  # a crash (segfault) in native code
                problems.append(f"worker crashed in the batch starting {batch[0][:3]}")
                break
    assert not problems, "\n".join(problems[:20])


def test_no_number_is_read_from_a_bool_or_a_string(
        requests_to_fuzz: dict[str, dict[str, Any]]) -> None:
    """Strict types: ``true``, ``"1.0"``, ``"1"`` are refused at every numeric field."""
    failures = []
    for name in ("track", "carry"):
        doc = requests_to_fuzz[name]
        for where, container, key, value in list(numeric_leaves(doc)):
            for new in (True, False, "1.0", "1"):
                container[key] = new
                try:
                    parse_request(doc)
                    failures.append(f"{name}: {where} = {new!r} accepted")
                except RequestError as err:
                    if not _names_the_field(err, where):
                        failures.append(f"{name}: {where} = {new!r} blamed {err.field}")
                finally:
                    container[key] = value
    assert not failures, "\n".join(failures[:20])


@pytest.mark.parametrize(("field", "value"), [
    ("dt", 1e308), ("dt", 1e-6), ("dt", 11.0), ("collision.influence_distance", 1e200),
    ("collision.safety_distance", 1e200), ("collision.gain", 1e300),
    ("collision.repulsion_weight", 1e300), ("solver.damping", 1e300),
    ("solver.slack_weight", 1e300), ("solver.joint_centering_weight", 1e300),
    ("solver.manipulability_weight", 1e300), ("solver.sample_tolerance", 5e-324),
    ("solver.equality_tolerance", 1e300), ("solver.corrector_iterations", 10**30),
])
def test_the_issue_values_are_request_errors(
        requests_to_fuzz: dict[str, dict[str, Any]], field: str, value: Any) -> None:
    """Issue 15 item 8: ``dt = 1e308`` (IndexError), ``influence_distance = 1e200`` and
    ``damping = 1e300`` (OverflowError) came back as PlanError with Python text."""
    doc = _mutated(requests_to_fuzz["track"], field, value)
    with pytest.raises(RequestError) as info:
        kdqp.plan(doc)
    assert info.value.field == field
    assert "Error" not in info.value.reason  # no Python exception text


@pytest.mark.parametrize(("shape", "field"), [
    ({"type": "cylinder", "radius": 1e160, "length": 1e160}, "obstacles[5].shape.radius"),
    ({"type": "box", "size": [1e155, 1e155, 1e155]}, "obstacles[5].shape.size[0]"),
])
def test_fcl_crash_sizes_are_request_errors(
        requests_to_fuzz: dict[str, dict[str, Any]], shape: dict[str, Any], field: str) -> None:
    """Issue 15 item 2: these sizes against a cylinder link segfaulted python-fcl."""
    doc = copy.deepcopy(requests_to_fuzz["track"])
    assert any(link["shape"]["type"] == "cylinder" for link in doc["robots"][0]["links"])
    doc["obstacles"].append({"name": "huge", "shape": shape})
    with pytest.raises(RequestError) as info:
        kdqp.plan(doc)
    assert info.value.field == field


def _finite_plan(doc: dict[str, Any]) -> PlanResult:
    result = kdqp.plan(doc)
    assert result.status in ("ok", "infeasible", "solver_failed", "relaxed")
    assert _finite(result)
    return result


def test_smallest_step_and_largest_times(requests_to_fuzz: dict[str, dict[str, Any]]) -> None:
    """The ends of ``dt`` and of the waypoint times plan (the fuzz skips long plans)."""
    track = requests_to_fuzz["track"]
    trajectory = ("task", "tools", 0, "trajectory")
    short = copy.deepcopy(track)
    _at(short, trajectory)["times"] = [0.0, 0.001, 0.002]
    short["dt"] = bounds.MIN_DT
    result = _finite_plan(short)
    assert len(result.t) == 201 if result.status == "ok" else result.failed_step is not None
    for start in (bounds.MAX_TIME - 0.02, -bounds.MAX_TIME):
        late = copy.deepcopy(track)
        _at(late, trajectory)["times"] = [start, start + 0.01, start + 0.02]
        result = _finite_plan(late)
        assert result.status == "ok" and result.t[0] == start
    coarse = copy.deepcopy(track)
    coarse["dt"] = bounds.MAX_DT
    assert len(_finite_plan(coarse).t) == 2
    tight = copy.deepcopy(track)
    _at(tight, trajectory)["times"] = [0.0, bounds.MIN_WAYPOINT_INTERVAL,
                                       2 * bounds.MIN_WAYPOINT_INTERVAL]
    tight["dt"] = bounds.MIN_DT
    _finite_plan(tight)


def _at(doc: Any, path: tuple[Any, ...]) -> Any:
    for key in path:
        doc = doc[key]
    return doc
