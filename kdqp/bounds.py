"""Physical plausibility bounds of every number in a request (one place for all of them).

The request schema (:mod:`kdqp.schemas`), the URDF converter (:mod:`kdqp.models.urdf`)
and the collision geometry (:mod:`kdqp.collision.geometry`) refuse any number outside
these bounds with a :class:`~kdqp.errors.RequestError` naming the field. They are
generous for any robot cell (a 2 km wide world, 200 m shapes, 1000 rad/s joints) but
keep every product the planner forms finite: no finite value that passes validation can
overflow, reach python-fcl with a size it cannot handle (it segfaults from ≈1e155 m), or
raise inside the planner. README.md's "Bounds" table lists them.

All values are SI: [m], [rad], [s].
"""

from __future__ import annotations

#: Largest ``|x|`` of a position coordinate [m]: poses (base, tool, waypoints, grasps,
#: shapes, obstacles) and joint axis points; also URDF ``<origin xyz>``.
MAX_COORDINATE = 1e3
#: Largest ``|component|`` of a joint axis direction (it is normalised).
MAX_AXIS_COMPONENT = 1e3
#: Smallest norm of a joint axis direction.
MIN_AXIS_NORM = 1e-9
#: Smallest shape size [m]: radius, length, box side.
MIN_SIZE = 1e-6
#: Largest shape size [m]: radius, length, box side; also ``|coordinate|`` of a mesh
#: vertex in its shape frame.
MAX_SIZE = 100.0
#: Largest ``|factor|`` of a URDF mesh ``scale``.
MAX_MESH_SCALE = 1e3
#: Largest ``|q|`` of a joint position limit or start value [rad] or [m]; also ``|angle|``
#: of a URDF ``<origin rpy>`` [rad].
MAX_JOINT_POSITION = 1e3
#: Speed limit range of a joint [rad/s] or [m/s].
MIN_JOINT_SPEED = 1e-6
MAX_JOINT_SPEED = 1e3
#: Acceleration limit range of a joint [rad/s²] or [m/s²].
MIN_JOINT_ACCELERATION = 1e-6
MAX_JOINT_ACCELERATION = 1e6
#: Jerk limit range of a joint [rad/s³] or [m/s³].
MIN_JOINT_JERK = 1e-6
MAX_JOINT_JERK = 1e9
#: Range of a Cartesian speed limit of the carried object [m/s] or [rad/s].
MIN_OBJECT_SPEED = 1e-6
MAX_OBJECT_SPEED = 1e3
#: Largest ``|h|`` of a helical joint's pitch [m/rad].
MAX_PITCH = 10.0
#: Largest ``|t|`` of a waypoint time [s] (11.6 days).
MAX_TIME = 1e6
#: Smallest interval between consecutive waypoints [s] (met within a relative 1e-6, so
#: that times such as ``k * 1e-4`` pass).
MIN_WAYPOINT_INTERVAL = 1e-4
#: Planning step range [s] (with the sample-count limit of the service).
MIN_DT = 1e-5
MAX_DT = 10.0
#: Range of a per-joint weight of the speed norm.
MIN_JOINT_WEIGHT = 1e-6
MAX_JOINT_WEIGHT = 1e6
#: Largest objective weight or gain: joint centering, manipulability, repulsion.
MAX_OBJECTIVE_WEIGHT = 1e6
#: Range of the task slack weight.
MIN_SLACK_WEIGHT = 1e-6
MAX_SLACK_WEIGHT = 1e12
#: Largest damping λ of the pseudo-inverse (λ² is added to ``N_s N_sᵀ``).
MAX_DAMPING = 100.0
#: Range of a tolerance (sample tolerance [m, rad], equality tolerance).
MIN_TOLERANCE = 1e-14
MAX_TOLERANCE = 1.0
#: Largest collision distance [m]: safety and influence distances.
MAX_DISTANCE = 10.0
#: Range of the velocity-damper gain ξ [m/s].
MIN_DAMPER_GAIN = 1e-6
MAX_DAMPER_GAIN = 100.0
#: Largest length of a name (robot, joint, link, shape, obstacle) and of a backend name.
MAX_NAME_LENGTH = 256
#: Largest ``after_joint`` index of a collision shape.
MAX_JOINT_INDEX = 10_000

__all__ = [
    "MAX_AXIS_COMPONENT", "MAX_COORDINATE", "MAX_DAMPER_GAIN", "MAX_DAMPING", "MAX_DISTANCE",
    "MAX_DT", "MAX_JOINT_ACCELERATION", "MAX_JOINT_INDEX", "MAX_JOINT_JERK", "MAX_JOINT_POSITION",
    "MAX_JOINT_SPEED", "MAX_JOINT_WEIGHT", "MAX_MESH_SCALE", "MAX_NAME_LENGTH",
    "MAX_OBJECTIVE_WEIGHT", "MAX_OBJECT_SPEED", "MAX_PITCH", "MAX_SIZE", "MAX_SLACK_WEIGHT",
    "MAX_TIME", "MAX_TOLERANCE", "MIN_AXIS_NORM", "MIN_DAMPER_GAIN", "MIN_DT",
    "MIN_JOINT_ACCELERATION", "MIN_JOINT_JERK", "MIN_JOINT_SPEED", "MIN_JOINT_WEIGHT",
    "MIN_OBJECT_SPEED", "MIN_SIZE", "MIN_SLACK_WEIGHT", "MIN_TOLERANCE", "MIN_WAYPOINT_INTERVAL",
]
