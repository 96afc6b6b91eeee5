"""The one seam between kdqp's numpy code and its C kernels.

Thirteen algorithms of the per-step path exist twice: in numpy (the reference) and in the C
extensions ``kdqp._kinematics`` and ``kdqp.collision._native`` (the same numbers to rounding,
without numpy's per-call overhead on arrays of a few rows). README.md, section "What runs
in C", lists them. This module alone decides which of the two runs:

* the environment variable ``KDQP_KERNELS`` = ``numpy``, ``native`` or ``auto`` (the
  default: ``native`` when both extensions are built, ``numpy`` otherwise), read once at
  the first choice, or :func:`set_default` / :func:`use` in the process, gives the
  process-wide choice;
* an explicit ``kernels=`` argument (``"numpy"`` or ``"native"``) of
  :class:`~kdqp.robot.RobotGroup`, :class:`~kdqp.equality.StepEquality` and
  :class:`~kdqp.collision.model.CollisionModel` overrides it for that object.

The compiled step (:mod:`kdqp.tick`, a whole planner step or controller tick in one C
call) follows the same choice: a planner built on ``numpy`` kernels never runs it.

The choice is resolved once, when an object is built (:func:`resolve`); the object then
holds the implementation of its kernel protocol: :class:`KinematicsKernels`,
:class:`EqualityKernels`, :class:`ShapeKernels` and :class:`StepKernels`. Each protocol has
a numpy and a C implementation, both in the module that owns the math (``kdqp.robot``,
``kdqp.equality``, ``kdqp.collision.distance``, ``kdqp.collision.model``). Free functions
(``sample_error``, ``swept_segments``, ``shape_distance``, ``polish_pair``, …) take the same
``kernels=`` argument, the process-wide choice by default. The velocity damper's bounds
(the thirteenth kernel, :mod:`kdqp.collision.damper`) call the C module of a model's
choice, :attr:`CollisionModel.native <kdqp.collision.model.CollisionModel.native>` (None:
numpy). Between Python
and C every index is int64 and every float float64; the tolerances the kernels use are
passed in or exported by the extensions (``CONSTANTS``) and tested equal to the Python ones.

Example::

    from kdqp import kernels
    with kernels.use("numpy"):  # everything built inside runs on numpy
        result = kdqp.plan(request)
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from kdqp.errors import KdqpError

__all__ = [
    "ENV",
    "NATIVE",
    "NUMPY",
    "Choice",
    "EqualityKernels",
    "EqualityLayout",
    "KernelsError",
    "KinematicsKernels",
    "NativeKernels",
    "ShapeKernels",
    "StepKernels",
    "available",
    "collision_extension",
    "default",
    "default_collision_extension",
    "kinematics_extension",
    "resolve",
    "set_default",
    "use",
]

Array = npt.NDArray[np.float64]
#: Index arrays (int64 between Python and C).
Index = npt.NDArray[Any]
#: A resolved choice.
Choice = Literal["numpy", "native"]
NUMPY: Choice = "numpy"
NATIVE: Choice = "native"
#: The environment variable of the process-wide choice.
ENV = "KDQP_KERNELS"


class KernelsError(KdqpError, ValueError):
    """An unknown kernels choice, or ``native`` when the C extensions are not built."""


_extensions: tuple[ModuleType | None, ModuleType | None] | None = None
_default: Choice | None = None
#: The collision C module of ``_default`` (None: numpy, or not chosen yet).
_default_collision: ModuleType | None = None


def _loaded() -> tuple[ModuleType | None, ModuleType | None]:
    """``(kdqp._kinematics, kdqp.collision._native)``, imported at first use (None: not
    built). Not at import: the collision extension's package imports this module."""
    global _extensions
    if _extensions is None:
        found: list[ModuleType | None] = []
        for name in ("kdqp._kinematics", "kdqp.collision._native"):
            try:
                found.append(importlib.import_module(name))
            except ImportError:  # optional extension: the numpy path is the fallback
                found.append(None)
        _extensions = (found[0], found[1])
    return _extensions


def available() -> bool:
    """Whether both C extensions are built and importable."""
    kin, col = _loaded()
    return kin is not None and col is not None


def _parse(value: str, source: str) -> Choice:
    """``numpy`` / ``native`` / ``auto`` (or empty) → a choice."""
    word = value.strip().lower()
    if word in ("", "auto"):
        return NATIVE if available() else NUMPY
    if word == NUMPY:
        return NUMPY
    if word == NATIVE:
        if not available():
            missing = [n for n, m in zip(("kdqp._kinematics", "kdqp.collision._native"),
                                         _loaded(), strict=True) if m is None]
            raise KernelsError(f"{source}: native kernels requested but "
                               f"{', '.join(missing)} is not built", field=source)
        return NATIVE
    raise KernelsError(f"{source}: expected 'numpy', 'native' or 'auto', got "
                       f"{value[:40]!r}", field=source)


def default() -> Choice:
    """The process-wide choice: ``KDQP_KERNELS`` (read at the first call), or the last
    :func:`set_default`."""
    if _default is None:
        _set(_parse(os.environ.get(ENV, ""), ENV))
    assert _default is not None
    return _default


def _set(choice: Choice) -> None:
    global _default, _default_collision
    _default = choice
    _default_collision = collision_extension(choice)


def set_default(choice: str | None) -> Choice:
    """Set the process-wide choice (``None``: back to ``KDQP_KERNELS``); returns the old one.

    Objects already built keep the kernels they resolved.
    """
    old = default()
    _set(_parse(os.environ.get(ENV, "") if choice is None else choice,
                ENV if choice is None else "kernels"))
    return old


@contextmanager
def use(choice: str) -> Iterator[Choice]:
    """Within the block, objects built without ``kernels=`` run on ``choice``."""
    old = set_default(choice)
    try:
        yield default()
    finally:
        set_default(old)


def resolve(kernels: str | None = None) -> Choice:
    """The choice of an object being built: ``kernels`` if given, else :func:`default`.

    Raises:
        KernelsError: an unknown choice, or ``native`` without the extensions.
    """
    if kernels is None:
        return _default if _default is not None else default()
    return _parse(kernels, "kernels")


def kinematics_extension(choice: Choice) -> ModuleType | None:
    """The C module ``kdqp._kinematics`` for ``native``, None for ``numpy``."""
    if choice != NATIVE:
        return None
    return (_extensions if _extensions is not None else _loaded())[0]


def default_collision_extension() -> ModuleType | None:
    """``collision_extension(default())``, without resolving again (for per-step callers)."""
    return _default_collision if _default is not None else collision_extension(default())


def collision_extension(choice: Choice) -> ModuleType | None:
    """The C module ``kdqp.collision._native`` for ``native``, None for ``numpy``."""
    if choice != NATIVE:
        return None
    return (_extensions if _extensions is not None else _loaded())[1]


class NativeKernels:
    """Base of the C implementations: holds its extension module as ``_lib``.

    Pickles without the module (objects holding kernels travel to worker processes) and
    imports it again where unpickled.

    Args:
        lib: The module (default: the extension of :attr:`family`).
    """

    #: ``"kinematics"`` (``kdqp._kinematics``) or ``"collision"`` (``kdqp.collision._native``).
    family = "kinematics"

    def __init__(self, lib: ModuleType | None = None) -> None:
        self._lib = lib if lib is not None else self._extension()

    def _extension(self) -> ModuleType:
        ext = _loaded()[0 if self.family == "kinematics" else 1]
        if ext is None:
            raise KernelsError(f"the {self.family} C extension is not built", field="kernels")
        return ext

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "_lib"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lib = self._extension()


# -- the kernel protocols ---------------------------------------------------------------
class KinematicsKernels(Protocol):
    """Batched forward kinematics of a :class:`~kdqp.robot.RobotGroup` (eqs. 17–18)."""

    def forward(self, basis: Array, s0: Array, tool0: Array, q: Array
                ) -> tuple[Array, Array, Array]:
        """Tools, current screws and body displacements of R robots padded to n joints.

        Args:
            basis: Rodrigues basis of every joint, n×R×4×12 (joint axis first).
            s0: Screws at ``q = 0`` in the world frame, n×R×6 ``[ω; v_O]``.
            tool0: Tool poses at ``q = 0``, R×4×4.
            q: Joint values, n×R [rad] or [m] (C-contiguous).

        Returns:
            ``(tools R×4×4, screws R×6×n, prefix (n+1)×R×4×4)`` (world frame).
        """
        ...


class EqualityKernels(Protocol):
    """The robot columns of a step's Kirchhoff–Davies equality and the sample pose gap."""

    def equality(self, layout: EqualityLayout, screws: Sequence[Array], tools: Array,
                 targets: Array, h: float, step: Array | None
                 ) -> tuple[Array, Array, Array] | None:
        """The robot columns of ``A``, ``b`` and the raw pose errors.

        Args:
            layout: Sizes and index arrays of the equality.
            screws: Per robot, its current screws (6×n_i, world frame, may be views).
            tools: Current tool poses (R×4×4).
            targets: Tool poses wanted at the end of the step (R×4×4).
            h: Step [s].
            step: Predicted joint steps, R×n_max padded with zeros, or None.

        Returns:
            ``(A (λc × n_vars), b (λc,), raw (R×6))`` without the free chains' columns, or
            None when a rotation error is near π (the C kernel leaves that to numpy).
        """
        ...

    def pose_gap(self, actual: Array, desired: Array) -> float:
        """Largest position [m] or rotation [rad] gap of R×4×4 pose pairs (NaN propagates)."""
        ...


@dataclass(frozen=True)
class EqualityLayout:
    """What the equality kernels read of a :class:`~kdqp.equality.StepEquality`.

    Attributes:
        lam: Rows per circuit λ (6, or 3 in the plane).
        n_vars: Columns of ``A``.
        n_max: Joints of the longest robot (the padded step's row length).
        rows: Twist rows kept, int64 (λ,).
        circuit_robot: Robot of each circuit, int64 (c,).
        circuit_sign: Sign σ of each circuit (c,).
        col_start: First column of each robot in ``A``, int64 (R,).
    """

    lam: int
    n_vars: int
    n_max: int
    rows: Index
    circuit_robot: Index
    circuit_sign: Array
    col_start: Index


class ShapeKernels(Protocol):
    """Pair queries of :mod:`kdqp.collision.distance` (batched over M pairs or one pair)."""

    def segments(self, a0: Array, a1: Array, ra: Array, b0: Array, b1: Array, rb: Array
                 ) -> tuple[Array, ...]:
        """Ball-swept segment pairs: ``(d, p_a, p_b, n, s, t)`` (M, M×3 ×3, M, M)."""
        ...

    def segment_box(self, a0: Array, a1: Array, ra: Array, half: Array, features: bool
                    ) -> tuple[Array, ...]:
        """Swept segments against boxes (box frames): ``(d, p_a, p_b, n)`` and, with
        ``features``, ``(fd, fa, fb, fn, t, ts)``."""
        ...

    def polish(self, a: Any, pose_a: Array, b: Any, pose_b: Array, start: Array
               ) -> tuple[Array, int]:
        """Certified closest points of two convex shapes (``CollisionShape``; 4×4 poses),
        from the projection of ``start`` on b: ``([p_a, p_b, n, distance, gap] (11,),
        evaluations)``."""
        ...

    def core(self, a: Any, pose_a: Array, b: Any, pose_b: Array) -> Array:
        """Signed distance of polytope cores (a may be swept): ``[d, p_a, p_b, n]`` (10,)."""
        ...

    def mesh_project(self, poly: Any, p: Array) -> tuple[int, Array]:
        """Closest point of a convex ``Polytope`` to ``p`` (shape frame): ``(k, q)``, k = −1
        inside."""
        ...


class StepKernels(Protocol):
    """The per-step phases of a :class:`~kdqp.collision.model.CollisionModel`."""

    def place(self, bodies: Sequence[Array], obj: Array | None, poses: Array) -> Array:
        """World poses of every element into ``poses`` (n×4×4); ``obj``: the carried
        object's pose (4×4) or None."""
        ...

    def broad_phase(self, poses: Array) -> Array:
        """Squared AABB gaps of every pair (P,) [m²]."""
        ...

    def exact(self, poses: Array) -> tuple[Index, Index, Array, Array, Array, Array, Array,
                                           float, int]:
        """The exact phase: broad phase, then the rows of the candidates.

        Args:
            poses: World poses of every element (n×4×4).

        Returns:
            ``(pairs, sub, d, p_a, p_b, n, local_a, lower, generic)``: the rows (m…): the
            closest points of the capsule and capsule–box candidates within ``d_i`` and of
            every generic candidate (``generic`` placeholder rows with ``sub = −1``, left to
            :func:`~kdqp.collision.distance.shape_distance`), then the extra rows; and the
            smallest bound of the other pairs and capsule candidates [m].

        Raises:
            CollisionError: a non-finite pose.
        """
        ...

    def rows(self, pairs: Index, point_a: Array, point_b: Array, normal: Array,
             screws: Sequence[Array], starts: Index, n_vars: int) -> Array:
        """Distance-rate rows ``J`` (m × n_vars)."""
        ...
