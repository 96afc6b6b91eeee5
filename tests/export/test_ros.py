"""The JointTrajectory export through rosbags' ROS 2 message types and a written bag."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from kdqp import export
from kdqp.errors import KdqpError
from kdqp.schemas import PlanResult

STORE = get_typestore(Stores.ROS2_JAZZY)


def test_cdr_round_trip(capped: tuple[dict[str, Any], PlanResult]) -> None:
    _, result = capped
    doc = export.to_joint_trajectory(result, "left")
    raw = bytes(STORE.serialize_cdr(export.to_ros_message(doc, STORE), export.MSGTYPE))
    back = STORE.deserialize_cdr(raw, export.MSGTYPE)
    assert export.from_ros_message(back) == doc
    # read the message's own fields, independently of from_ros_message
    assert list(back.joint_names) == doc["joint_names"]
    assert len(back.points) == len(doc["points"])
    p, q = back.points[11], doc["points"][11]
    assert back.points[11].positions.dtype == np.float64
    assert np.array_equal(p.positions, q["positions"])
    assert np.array_equal(p.velocities, q["velocities"])
    assert np.array_equal(p.accelerations, q["accelerations"])
    assert (p.time_from_start.sec, p.time_from_start.nanosec) == (0, 220_000_000)


def test_bag_reads_back(tmp_path: Path, capped: tuple[dict[str, Any], PlanResult]) -> None:
    _, result = capped
    bag = tmp_path / "plan"
    topics = export.write_rosbag(result, bag, stamp_ns=1_700_000_000_000_000_000)
    assert topics == ["/left/joint_trajectory", "/right/joint_trajectory"]
    seen: dict[str, Any] = {}
    with Reader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            t: export.MSGTYPE for t in topics}
        for conn, stamp, raw in reader.messages():
            assert stamp == 1_700_000_000_000_000_000
            assert conn.topic not in seen  # one message per robot
            seen[conn.topic] = STORE.deserialize_cdr(raw, conn.msgtype)
    for name, topic in zip(("left", "right"), topics, strict=True):
        assert export.from_ros_message(seen[topic]) == export.to_joint_trajectory(result, name)


def test_bag_refuses_an_existing_path(tmp_path: Path,
                                      capped: tuple[dict[str, Any], PlanResult]) -> None:
    with pytest.raises(KdqpError, match="exists"):
        export.write_rosbag(capped[1], tmp_path)


def test_bag_without_rosbags_says_which_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capped: tuple[dict[str, Any], PlanResult]) -> None:
    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)  # import fails
    with pytest.raises(KdqpError, match=r"kdqp\[ros\]"):
        export.write_rosbag(capped[1], tmp_path / "bag")
    assert not (tmp_path / "bag").exists()
