"""The kernel seam (:mod:`kdqp.kernels`): one choice, resolved at construction, and the
constants the C kernels share with the Python code.

Also the fixtures that run a test on both paths (imported by the other test modules):
``kernel_path`` (parametrised over ``numpy`` and ``native``: the process-wide choice for the
test) and ``both`` (``run(f)`` → ``(f() on numpy, f() on native)``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from kdqp import kernels
from kdqp.collision import distance as cdist
from kdqp.collision import model as cmodel
from kdqp.collision import native

#: The two paths.
PATHS = ["numpy", "native"]


@pytest.fixture(params=PATHS)
def kernel_path(request: pytest.FixtureRequest) -> Iterator[str]:
    """Run a test with the process-wide choice ``numpy``, then ``native``."""
    with kernels.use(str(request.param)) as choice:
        yield choice


@pytest.fixture()
def both() -> Iterator[Any]:
    """``run(f)``: ``(f() built and run on numpy, f() on native)``."""

    def run(f: Any) -> tuple[Any, Any]:
        with kernels.use("numpy"):
            ref = f()
        with kernels.use("native"):
            got = f()
        return ref, got

    yield run


def roboturb_robot() -> Any:
    from kdqp.compile import robot_from_spec
    from kdqp.models.roboturb import roboturb

    return robot_from_spec(roboturb("a"), "robots[0]")


def test_the_extensions_are_built_and_auto_chooses_them() -> None:
    """The package builds both extensions (gcc is on every machine it targets); with
    ``KDQP_KERNELS`` unset the default is native."""
    assert kernels.available(), "the C extensions were not built"
    if os.environ.get(kernels.ENV, "auto").strip().lower() in ("", "auto"):
        assert kernels.default() == "native"


def test_explicit_argument_beats_the_default() -> None:
    from kdqp.robot import RobotGroup

    robots = [roboturb_robot()]
    for default in PATHS:
        with kernels.use(default):
            assert RobotGroup(robots).kernels == default
            for explicit in PATHS:
                assert RobotGroup(robots, kernels=explicit).kernels == explicit


def test_choice_is_resolved_once_at_construction() -> None:
    from kdqp.robot import NativeKinematics, NumpyKinematics, RobotGroup

    with kernels.use("numpy"):
        group = RobotGroup([roboturb_robot()])
    with kernels.use("native"):
        assert group.kernels == "numpy" and isinstance(group._kernels, NumpyKinematics)
        assert isinstance(RobotGroup([roboturb_robot()])._kernels, NativeKinematics)


def test_use_restores_the_choice_after_an_error() -> None:
    before = kernels.default()
    with pytest.raises(RuntimeError), kernels.use("numpy" if before == "native" else "native"):
        raise RuntimeError
    assert kernels.default() == before


@pytest.mark.parametrize("word", ["fast", "NATIVE-ish", "1"])
def test_unknown_choices_are_refused(word: str) -> None:
    with pytest.raises(kernels.KernelsError, match="expected 'numpy', 'native' or 'auto'"):
        kernels.resolve(word)
    with pytest.raises(ValueError, match="kernels"):
        kernels.set_default(word)


def test_choice_words_are_case_and_space_tolerant() -> None:
    assert kernels.resolve(" NumPy ") == "numpy"
    assert kernels.resolve("Native") == "native"
    assert kernels.resolve("auto") == "native"


def _run(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = dict(os.environ)
    full.pop(kernels.ENV, None)
    full.update(env or {})
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=full, check=False, timeout=120)


def test_environment_variable_sets_the_process_default() -> None:
    code = ("from kdqp import kernels\n"
            "from kdqp.collision import native\n"
            "print(kernels.default(), native.kernels() is None)\n")
    assert _run(code, {kernels.ENV: "numpy"}).stdout.split() == ["numpy", "True"]
    assert _run(code, {kernels.ENV: "native"}).stdout.split() == ["native", "False"]
    assert _run(code, {kernels.ENV: "auto"}).stdout.split() == ["native", "False"]
    bad = _run(code, {kernels.ENV: "gpu"})
    assert bad.returncode != 0 and "KDQP_KERNELS: expected" in bad.stderr


def test_missing_extension_means_numpy_and_native_is_refused() -> None:
    """Without an extension (its import fails) auto is numpy everywhere; asking for
    native names what is missing."""
    code = ("import sys\n"
            "sys.modules['kdqp._kinematics'] = None\n"
            "from kdqp import kernels\n"
            "from kdqp.robot import RobotGroup\n"
            "from kdqp.collision import native\n"
            "assert not kernels.available() and kernels.default() == 'numpy'\n"
            "assert native.kernels() is None\n"
            "try:\n"
            "    kernels.resolve('native')\n"
            "except kernels.KernelsError as exc:\n"
            "    print(exc)\n")
    out = _run(code)
    assert out.returncode == 0, out.stderr
    assert "kdqp._kinematics is not built" in out.stdout


def test_native_shim_follows_the_default() -> None:
    """``kdqp.collision.native.kernels()``: the chosen collision C module or None."""
    with kernels.use("native"):
        assert native.kernels() is kernels.collision_extension("native") is not None
    with kernels.use("numpy"):
        assert native.kernels() is None


# -- constants: defined once, exported by the extensions, equal here ---------------------
def test_collision_constants_are_the_kernels() -> None:
    lib = kernels.collision_extension("native")
    assert lib is not None
    consts = lib.CONSTANTS
    assert consts == {
        "EPS": cdist._EPS,
        "DEPTH_TIE": cdist.DEPTH_TIE,
        "CORE_TIE": cdist.CORE_TIE,
        "KIND_SWEPT_SWEPT": cmodel.SWEPT_SWEPT,
        "KIND_SWEPT_BOX": cmodel.SWEPT_BOX,
        "KIND_GENERIC": cmodel.GENERIC,
        "SHAPE_SPHERE": cdist.NATIVE_SHAPE["sphere"],
        "SHAPE_CAPSULE": cdist.NATIVE_SHAPE["capsule"],
        "SHAPE_BOX": cdist.NATIVE_SHAPE["box"],
        "SHAPE_CYLINDER": cdist.NATIVE_SHAPE["cylinder"],
        "ROWS_PER_SWEPT_SWEPT": cmodel.ROWS_PER_KIND[cmodel.SWEPT_SWEPT],
        "ROWS_PER_SWEPT_BOX": cmodel.ROWS_PER_KIND[cmodel.SWEPT_BOX],
    }
    assert {name: getattr(cdist, f"POLISH_{name}") for name in lib.POLISH} == lib.POLISH
    assert set(lib.POLISH) == {n[len("POLISH_"):] for n in dir(cdist) if n.startswith("POLISH_")}


def test_kinematics_constants_are_se3_log6_branches() -> None:
    """The C log of the equality refuses exactly where kdqp.se3.log6 leaves its fast
    branch (cos θ ≤ LOG_NEAR_PI_COS), so the numpy fallback takes over there."""
    from kdqp.se3 import exp6

    lib = kernels.kinematics_extension("native")
    assert lib is not None
    consts = lib.CONSTANTS
    assert set(consts) == {"LOG_NEAR_PI_COS", "LOG_SMALL_ANGLE"}
    near_pi = float(np.arccos(consts["LOG_NEAR_PI_COS"]))
    one = np.zeros((1, 6, 1))
    i64 = np.int64
    for theta, usable in ((near_pi - 1e-6, True), (near_pi + 1e-6, False)):
        target = exp6(np.array([0.0, 0.0, theta, 0.0, 0.0, 0.0]))[None]
        a, b, raw = np.empty((6, 1)), np.empty(6), np.empty((1, 6))
        ok = lib.equality(1, 6, 1, 0.01, [one[0]], np.eye(4)[None], target, np.zeros(0),
                          np.arange(6, dtype=i64), np.zeros(1, dtype=i64), np.ones(1),
                          np.zeros(1, dtype=i64), a, b, raw)
        assert ok == usable
        if ok:
            np.testing.assert_allclose(raw[0, 2], theta, rtol=0, atol=1e-12)


def test_objects_holding_c_kernels_pickle() -> None:
    """Objects that resolved the C kernels travel to worker processes: they pickle without
    the extension module, import it again and compute the same."""
    import pickle

    from kdqp.collision.model import CollisionModel
    from kdqp.compile import compile_request
    from kdqp.paper import paper_request
    from kdqp.robot import NativeKinematics, RobotGroup
    from kdqp.scenes import bench_obstacles, scene_request

    problem = compile_request(paper_request())
    robot = problem.system.robots[0]
    robot.kinematics_with_bodies(np.zeros(robot.dof))  # caches a RobotGroup on the robot
    again = pickle.loads(pickle.dumps(problem))
    q = np.linspace(-0.5, 0.5, robot.dof)
    np.testing.assert_array_equal(again.system.robots[0].tool_in_world(q),
                                  robot.tool_in_world(q))
    group = RobotGroup(problem.system.robots, kernels="native")
    copy = pickle.loads(pickle.dumps(group))
    assert isinstance(copy._kernels, NativeKinematics) and copy._kernels._lib is not None
    bench = compile_request(scene_request("qp", bench_obstacles()))
    assert bench.scene is not None
    model = CollisionModel(bench.system.robots, list(bench.scene.elements),
                           list(bench.scene.pairs), 0.3, kernels="native")
    assert pickle.loads(pickle.dumps(model)).native is model.native is not None
