"""Online control benchmark: kdqp's controller tick against pink, PlaCo and mink.

Two tasks, the same for every library (same start, targets, tick, limits, solver):

* **dual**: the dual-Panda tray of ``examples/dual_panda_tray.py`` (two 7-DOF Pandas at
  y = ±0.7 m facing each other, both from Franka's "ready" pose, holding one tray with
  a hard closure); the tray sways, lifts and yaws (``tray_path``) over ``--duration``.
* **single**: one Panda's hand TCP tracking ``examples/bench_pink.py``'s tool circle
  (0.1 m circle with a ±0.3 rad swing, period 4 s) from the "ready" pose.

Every tick starts from the measured joints ``q_k`` of a perfect simulated robot
(``q_{k+1} = q_k + dt · q̇_k``, outside the timed region) and asks for the tools' poses
at ``t_{k+1}``: kdqp through the public :meth:`kdqp.Controller.step` with the target's
pose at ``t_k`` and its feedforward twist ``log(T_{k+1} T_k⁻¹) / dt`` (so
``exp(dt · twist) · T_k = T_{k+1}``), the others with the pose at ``t_{k+1}`` as their
frame-task target (task gain 1, the dead-beat equivalent of kdqp's feedback gain 1).
All four use the joint position limits and speed limits of :mod:`kdqp.models.panda` (the
peers read them from one two-Panda URDF made from example-robot-data's ``panda.urdf``
by :func:`_peers.pandas_urdf`, bases placed as in the tray example; kdqp's acceleration
and jerk limits are taken out so the limits are the same); kdqp, pink and mink solve
with daqp (through qpsolvers for pink and mink), PlaCo with its own C++ QP solver:

* **kdqp**: :class:`kdqp.Controller` (carry: the tray's pose and the closure are equality
  constraints of its QP; track: the tool's pose is).
* **pink**: ``FrameTask`` per hand TCP (costs 1) in the cost, ``ConfigurationLimit`` +
  ``VelocityLimit``, the closure as a ``RelativeFrameTask`` in ``constraints=`` (a hard
  equality of the QP); tick = ``Configuration.update(q)`` (forward kinematics and
  Jacobians), ``set_target``, ``solve_ik``.
* **PlaCo**: ``KinematicsSolver`` with the floating base masked, joint and velocity
  limits on, ``add_frame_task`` per hand TCP (``soft``, weights 1), the closure as
  ``add_relative_frame_task`` configured ``hard``; tick = write ``state.q``,
  ``update_kinematics``, set ``T_world_frame``, one ``solve(False)`` (its step Δq / dt).
* **mink**: MuJoCo loads the same URDF; ``FrameTask`` per TCP body (costs 1),
  ``ConfigurationLimit`` + ``VelocityLimit``, the closure a ``RelativeFrameTask`` in
  ``constraints=`` (hard); tick = ``Configuration.update(q)``, ``set_target``,
  ``solve_ik``.

The timed tick is only the library's work (targets precomputed for all). Task and
closure errors are measured after each tick on kdqp's Panda model (the same kinematics
as the URDF, to 1e-9 m: ``tests/test_bench_online.py``): the task error is the largest
TCP position gap to its target [m], the closure error the position disagreement of the
tray poses the two grasps imply [m]. Per library the run with the smallest median of
``--repeat`` runs (after one warm-up run) is kept.

pink comes with ``.[dev]``; PlaCo and mink are the optional ``bench`` extra
(``pip install -e ".[bench]"``; PlaCo pins its own pinocchio): a library that is not
installed is skipped with a note.

Run ``python examples/bench_online.py [--duration S] [--dt S] [--repeat N]
[--only kdqp,pink,placo,mink] [--json bench_online.json]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.compile import robot_from_spec
from kdqp.controller import Tick
from kdqp.interpolation import PoseTrajectory
from kdqp.models.panda import Q_READY, QD_MAX, panda
from kdqp.robot import Robot
from kdqp.schemas import Pose
from kdqp.se3 import Array, inverse, log6, pose_distance

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _peers  # noqa: E402
from bench_pink import request as track_request  # noqa: E402
from bench_pink import trajectory_waypoints  # noqa: E402
from dual_panda_tray import BASES, build_request, tray_path  # noqa: E402

LIBRARIES = ("kdqp", "pink", "placo", "mink")
#: A tick function: measured joints (n,) and tick index → the library's answer.
TickFn = Callable[[Array, int], Any]


@dataclass(frozen=True)
class Case:
    """One benchmark task.

    Attributes:
        name: ``dual`` or ``single``. arms: Arm name → base pose in the world (4×4).
        q0: Start joints (n,) [rad], arm by arm. dt: Tick [s].
        tools: Per tick time, each arm's TCP target (K+1 × R × 4 × 4, world).
        twists: Per tick, each TCP's feedforward twist ``[ω; v]`` (K × R × 6).
        description: kdqp's controller description.
        obj: Carry: the tray's poses (K+1 × 4 × 4) and twists (K × 6); else None.
    """

    name: str
    arms: dict[str, Array]
    q0: Array
    dt: float
    tools: Array
    twists: Array
    description: dict[str, Any]
    obj: tuple[Array, Array] | None = None

    @property
    def ticks(self) -> int:
        """Number of ticks K."""
        return int(self.twists.shape[0])

    @property
    def closure(self) -> Array | None:
        """Dual: the second TCP in the first TCP's frame (4×4, constant: the closure);
        else None."""
        if self.obj is None:
            return None
        return inverse(self.tools[0, 0]) @ self.tools[0, 1]


def _twists(poses: Array, dt: float) -> Array:
    """World twists taking each pose to the next within ``dt`` (K × 6)."""
    return np.stack([log6(poses[k + 1] @ inverse(poses[k])) / dt
                     for k in range(poses.shape[0] - 1)])


def _same_limits(description: dict[str, Any]) -> dict[str, Any]:
    """The description without acceleration and jerk limits (the peers have none)."""
    for robot in description["robots"]:
        for joint in robot["joints"]:
            joint.pop("max_acceleration", None)
            joint.pop("max_jerk", None)
    return description


def _base(name: str) -> Array:
    (x, y, z), yaw = BASES[name]
    pose = Pose(position=[x, y, z], quat_xyzw=[0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    return pose.matrix()


def dual_case(duration: float, dt: float) -> Case:
    """The dual-Panda tray carry at tick ``dt`` [s] over ``duration`` [s]."""
    req, grasps = build_request(duration, dt, collision=False)
    del req["task"]["trajectory"], req["task"]["object_links"]
    arms = {n: _base(n) for n in BASES}
    left = robot_from_spec(panda("left", Pose.from_matrix(arms["left"])), "left")
    start = left.tool_in_world(np.array(Q_READY)) @ inverse(grasps["left"])
    times = np.arange(round(duration / dt) + 1) * dt
    trays = np.stack([tray_path(float(t), duration, start) for t in times])
    tools = np.stack([trays @ grasps[n] for n in BASES], axis=1)
    return Case("dual", arms, np.tile(Q_READY, 2), dt, tools,
                np.stack([_twists(tools[:, i], dt) for i in range(2)], axis=1),
                _same_limits(req), obj=(trays, _twists(trays, dt)))


def single_case(duration: float, dt: float) -> Case:
    """One Panda tracking bench_pink's tool circle at tick ``dt`` [s]."""
    robot = robot_from_spec(panda("panda"), "panda")
    times, poses = trajectory_waypoints(duration, robot.tool_in_world(np.array(Q_READY)))
    req = track_request(times, poses, dt, "qp")
    del req["task"]["tools"][0]["trajectory"]
    samples = PoseTrajectory(times, poses).poses(np.arange(round(duration / dt) + 1) * dt)
    return Case("single", {"panda": np.eye(4)}, np.array(Q_READY), dt, samples[:, None],
                _twists(samples, dt)[:, None], _same_limits(req))


def kdqp_tick(case: Case) -> TickFn:
    """kdqp: one public :meth:`kdqp.Controller.step` per tick."""
    controller = kdqp.Controller(case.description)
    dt = case.dt
    if case.obj is not None:
        trays, tray_twists = case.obj

        def carry(q: Array, k: int) -> Any:
            return controller.step(q, trays[k], tray_twists[k], dt)
        return carry
    tools = [list(p) for p in case.tools]
    twists = [list(v) for v in case.twists]

    def track(q: Array, k: int) -> Any:
        return controller.step(q, tools[k], twists[k], dt)
    return track


def _urdf(case: Case) -> str:
    return _peers.pandas_urdf(case.arms)


def _tcps(case: Case) -> list[str]:
    return [f"{arm}_{_peers.TOOL_FRAME}" for arm in case.arms]


def pink_tick(case: Case) -> TickFn:
    """pink (module docstring): FrameTasks, limits, the closure as a hard constraint."""
    import pink
    import pinocchio as pin
    from pink.limits import ConfigurationLimit, VelocityLimit
    from pink.tasks import FrameTask, RelativeFrameTask

    model = pin.buildModelFromXML(_urdf(case))
    _check_order(case, [model.names[i] for i in range(1, model.njoints)])
    configuration = pink.Configuration(model, model.createData(), case.q0.copy())
    tcps = _tcps(case)
    tasks = [FrameTask(f, position_cost=1.0, orientation_cost=1.0) for f in tcps]
    constraints = []
    if case.closure is not None:
        closure = RelativeFrameTask(tcps[1], tcps[0], position_cost=1.0, orientation_cost=1.0)
        closure.set_target(pin.SE3(case.closure))
        constraints.append(closure)
    limits = [ConfigurationLimit(model), VelocityLimit(model)]
    targets = [[pin.SE3(t) for t in tools] for tools in case.tools]
    dt = case.dt

    def tick(q: Array, k: int) -> Any:
        configuration.update(q)
        for task, target in zip(tasks, targets[k + 1], strict=True):
            task.set_target(target)
        return pink.solve_ik(configuration, tasks, dt, solver="daqp", limits=limits,
                             constraints=constraints)
    return tick


def placo_tick(case: Case) -> TickFn:
    """PlaCo (module docstring): soft frame tasks, a hard relative frame task."""
    import placo

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pandas.urdf"
        path.write_text(_urdf(case))
        robot = placo.RobotWrapper(str(path))
    names = _peers.joint_names(list(case.arms))
    offsets = [robot.get_joint_offset(n) for n in names]
    if offsets != list(range(7, 7 + len(names))):  # after the floating base
        raise RuntimeError(f"PlaCo joint offsets {offsets} are not 7…")
    solver = placo.KinematicsSolver(robot)
    solver.mask_fbase(True)
    solver.enable_joint_limits(True)
    solver.enable_velocity_limits(True)
    solver.dt = case.dt
    tcps = _tcps(case)
    tasks = []
    for i, frame in enumerate(tcps):
        task = solver.add_frame_task(frame, case.tools[0, i])
        task.configure(frame, "soft", 1.0, 1.0)
        tasks.append(task)
    if case.closure is not None:
        closure = solver.add_relative_frame_task(tcps[0], tcps[1], case.closure)
        closure.configure("closure", "hard", 1.0, 1.0)
    full = robot.state.q.copy()  # the (masked) floating base at the origin, then the joints
    state, dt = robot.state, case.dt
    targets = case.tools

    def tick(q: Array, k: int) -> Any:
        full[7:] = q
        state.q = full
        robot.update_kinematics()
        for task, target in zip(tasks, targets[k + 1], strict=True):
            task.T_world_frame = target
        return solver.solve(False)[6:] / dt  # the step Δq (floating base first) over dt
    return tick


def mink_tick(case: Case) -> TickFn:
    """mink (module docstring): MuJoCo model of the same URDF, hard closure."""
    import mink
    import mujoco

    model = mujoco.MjModel.from_xml_string(_urdf(case))
    _check_order(case, [model.joint(i).name for i in range(model.njnt)])
    configuration = mink.Configuration(model, case.q0.copy())
    tcps = _tcps(case)
    tasks = [mink.FrameTask(f, "body", position_cost=1.0, orientation_cost=1.0) for f in tcps]
    constraints = []
    if case.closure is not None:
        closure = mink.RelativeFrameTask(tcps[1], "body", tcps[0], "body", position_cost=1.0,
                                         orientation_cost=1.0)
        closure.set_target(mink.SE3.from_matrix(case.closure))
        constraints.append(closure)
    names = _peers.joint_names(list(case.arms))
    vmax = {n: QD_MAX[i % 7] for i, n in enumerate(names)}
    limits = [mink.ConfigurationLimit(model), mink.VelocityLimit(model, vmax)]
    targets = [[mink.SE3.from_matrix(t) for t in tools] for tools in case.tools]
    dt = case.dt

    def tick(q: Array, k: int) -> Any:
        configuration.update(q)
        for task, target in zip(tasks, targets[k + 1], strict=True):
            task.set_target(target)
        return mink.solve_ik(configuration, tasks, dt, "daqp", limits=limits,
                             constraints=constraints)
    return tick


def _check_order(case: Case, names: list[str]) -> None:
    """The library's joints are kdqp's, in kdqp's order (no permutation per tick)."""
    expected = _peers.joint_names(list(case.arms))
    if names != expected:
        raise RuntimeError(f"joint order {names[:3]}… is not {expected[:3]}…")


FACTORIES: dict[str, Callable[[Case], TickFn]] = {
    "kdqp": kdqp_tick, "pink": pink_tick, "placo": placo_tick, "mink": mink_tick}


def _speeds(answer: Any) -> tuple[Array, bool]:
    """A library's answer as joint speeds (n,) and whether the tick succeeded."""
    if isinstance(answer, Tick):
        return np.concatenate(answer.qd), answer.status == "ok"
    return np.asarray(answer, dtype=float), True


def drive(tick: TickFn, case: Case) -> tuple[Array, Array, int]:
    """All ticks on the perfect robot: per-tick wall times (K,) [s], the joints
    (K+1 × n) [rad] and the number of failed ticks (exception or status not ok)."""
    q = case.q0.copy()
    qs, wall, failed = [q], np.zeros(case.ticks), 0
    for k in range(case.ticks):
        start = time.perf_counter()
        try:
            answer = tick(q, k)
        except Exception:  # a peer's solver gave up: the robot holds still
            answer = None
        wall[k] = time.perf_counter() - start
        qd, ok = (q, False) if answer is None else _speeds(answer)
        if not ok:
            qd, failed = np.zeros_like(q), failed + 1
        q = q + case.dt * qd
        qs.append(q)
    return wall, np.asarray(qs), failed


def errors(case: Case, q: Array) -> dict[str, float | None]:
    """Largest task error [m], [rad] and closure error [m], [rad] after the ticks,
    measured on kdqp's Panda model."""
    robots: list[Robot] = [robot_from_spec(panda(n, Pose.from_matrix(b)), n)
                           for n, b in case.arms.items()]
    # Per arm, the TCP → tray transform (inverse of its grasp).
    ungrasp = [] if case.obj is None else [
        inverse(case.tools[0, i]) @ case.obj[0][0] for i in range(len(robots))]
    task_m = task_rad = closure_m = closure_rad = 0.0
    for k in range(1, q.shape[0]):
        reached = [r.tool_in_world(q[k, 7 * i:7 * i + 7]) for i, r in enumerate(robots)]
        for i, pose in enumerate(reached):
            m, rad = pose_distance(pose, case.tools[k, i])
            task_m, task_rad = max(task_m, m), max(task_rad, rad)
        if case.obj is not None:
            trays = [t @ g for t, g in zip(reached, ungrasp, strict=True)]
            m, rad = pose_distance(trays[0], trays[1])
            closure_m, closure_rad = max(closure_m, m), max(closure_rad, rad)
    dual = case.obj is not None
    return {"max_task_error_m": task_m, "max_task_error_rad": task_rad,
            "max_closure_error_m": closure_m if dual else None,
            "max_closure_error_rad": closure_rad if dual else None}


def measure(library: str, case: Case, repeat: int) -> dict[str, Any]:
    """One library on one case: the fastest of ``repeat`` runs after a warm-up, or
    ``{"skipped": why}`` when the library is not installed."""
    try:
        make = FACTORIES[library]
        make(case)  # imports, model loading
    except ImportError as exc:
        return {"skipped": f"{type(exc).__name__}: {exc}"}
    runs = [drive(make(case), case) for _ in range(repeat + 1)][1:]
    wall, q, failed = min(runs, key=lambda r: float(np.median(r[0])))
    return {"ticks": case.ticks, "median_us": float(np.median(wall)) * 1e6,
            "p90_us": float(np.percentile(wall, 90)) * 1e6, "failed_ticks": failed,
            **errors(case, q)}


def report(results: dict[str, dict[str, Any]], dt: float) -> None:
    """Print the table of one run."""
    print(f"tick dt = {dt * 1e3:g} ms (targets at {1.0 / dt:g} Hz), daqp, position + speed "
          "limits, perfect simulated robot")
    head = (f"{'task':<8}{'library':<8}{'median µs':>11}{'p90 µs':>10}{'task err m':>12}"
            f"{'closure m':>12}{'failed':>8}")
    print(head)
    print("-" * len(head))
    for case, rows in results.items():
        for library, r in rows.items():
            if "skipped" in r:
                print(f"{case:<8}{library:<8}  skipped: {r['skipped'][:80]}")
                continue
            closure = "-" if r["max_closure_error_m"] is None else \
                f"{r['max_closure_error_m']:.1e}"
            print(f"{case:<8}{library:<8}{r['median_us']:>11.1f}{r['p90_us']:>10.1f}"
                  f"{r['max_task_error_m']:>12.1e}{closure:>12}{r['failed_ticks']:>8d}")


def run(duration: float = 4.0, dt: float = 1e-3, *, repeat: int = 3,
        libraries: tuple[str, ...] = LIBRARIES, verbose: bool = True) -> dict[str, Any]:
    """Every library on both tasks.

    Args:
        duration: Length of each task's motion [s].
        dt: Tick [s].
        repeat: Timed runs per library and task, after one warm-up run.
        libraries: Which of :data:`LIBRARIES` to run.
        verbose: Print the table.

    Returns:
        ``{"dt", "duration", "dual": {library: row}, "single": {library: row}}``; a row is
        ``{"ticks", "median_us", "p90_us", "failed_ticks", "max_task_error_m",
        "max_task_error_rad", "max_closure_error_m", "max_closure_error_rad"}`` (closure
        None on ``single``) or ``{"skipped": reason}``.
    """
    results: dict[str, dict[str, Any]] = {}
    for case in (dual_case(duration, dt), single_case(duration, dt)):
        results[case.name] = {lib: measure(lib, case, repeat) for lib in libraries}
    if verbose:
        report(results, dt)
    return {"dt": dt, "duration": duration, **results}


def main(argv: list[str] | None = None) -> int:
    """Command line entry point: print the table and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="motion length [s]")
    parser.add_argument("--dt", type=float, default=1e-3, help="tick [s]")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--only", default=",".join(LIBRARIES))
    parser.add_argument("--json", type=Path, default=Path("bench_online.json"))
    args = parser.parse_args(argv)
    libraries = tuple(x.strip() for x in args.only.split(",") if x.strip())
    unknown = sorted(set(libraries) - set(LIBRARIES))
    if unknown:
        parser.error(f"--only: unknown {unknown}, choose from {LIBRARIES}")
    out = run(args.duration, args.dt, repeat=args.repeat, libraries=libraries)
    out["machine"] = {"python": platform.python_version(), "platform": platform.platform(),
                      "load_average": list(_load())}
    args.json.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0


def _load() -> tuple[float, ...]:
    import os

    return os.getloadavg()


if __name__ == "__main__":
    raise SystemExit(main())
