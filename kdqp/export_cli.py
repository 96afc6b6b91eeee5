"""``kdqp plan --export ros|csv|rosbag [--robot NAME] [-o PATH]``: write a plan for a controller.

The export replaces the result JSON (see :mod:`kdqp.export` for the sample semantics):

* ``ros``: the ROS 2 ``trajectory_msgs/JointTrajectory`` as JSON, to ``-o`` or stdout;
  one robot's with ``--robot`` (or when the plan has one), else an object keyed by robot.
* ``csv``: ``t, <joint>.q…, <joint>.qd…, <joint>.qdd…``, to ``-o`` or stdout. A plan of
  several robots needs ``--robot``, or ``-o out.csv`` writes ``out_<robot>.csv`` for each.
* ``rosbag``: a ROS 2 bag directory at ``-o`` (required), one ``JointTrajectory`` message
  per robot on ``/<robot>/joint_trajectory``; needs the ``ros`` extra.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from kdqp import export
from kdqp.errors import KdqpError

FORMATS = ("ros", "csv", "rosbag")


def add_arguments(plan: argparse.ArgumentParser) -> None:
    """Add ``--export`` and ``--robot`` to the ``kdqp plan`` parser."""
    plan.add_argument("--export", choices=FORMATS, help="write the plan for a controller "
                      "instead of the result JSON: ROS 2 JointTrajectory JSON, CSV, or a ROS 2 "
                      "bag directory (-o)")
    plan.add_argument("--robot", help="the robot to export (default: every robot)")


def write(result: Any, args: argparse.Namespace) -> None:
    """Write ``result`` in the format ``args.export`` to ``args.output`` (or stdout).

    Raises:
        KdqpError: unknown robot, missing ``-o``, a file that cannot be written, or
            ``rosbags`` not installed.
    """
    robot, output = args.robot, args.output
    if args.export == "rosbag":
        if not output:
            raise KdqpError("--export rosbag needs -o DIRECTORY (the bag to create)")
        topics = export.write_rosbag(_only(result, robot), output)
        print(f"kdqp plan: wrote {output} ({', '.join(topics)})", file=sys.stderr)
        return
    if args.export == "ros":
        doc: Any = (export.to_joint_trajectories(result) if robot is None and
                    len(result.robots) > 1 else export.to_joint_trajectory(result, robot))
        _emit(json.dumps(doc) + "\n", output)
        return
    if robot is not None or len(result.robots) == 1 or not output:
        _emit(export.to_csv(result, robot), output)
        return
    base = Path(output)
    for traj in result.robots:
        _emit(export.to_csv(result, traj.name),
              str(base.with_name(f"{base.stem}_{traj.name}{base.suffix or '.csv'}")))


def _only(result: Any, robot: str | None) -> Any:
    """``result`` with only ``robot`` (all robots when ``None``)."""
    if robot is None:
        return result
    export.robot_samples(result, robot)  # unknown robot: RequestError naming it
    return result.model_copy(update={"robots": [r for r in result.robots if r.name == robot]})


def _emit(text: str, output: str | None) -> None:
    if not output:
        sys.stdout.write(text)
        return
    try:
        Path(output).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise KdqpError(f"cannot write {output}: {exc.strerror or exc}") from None
