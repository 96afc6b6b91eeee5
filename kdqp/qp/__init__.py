"""Building (:mod:`kdqp.qp.problem`) and solving (:mod:`kdqp.qp.solve`) the step QP."""

from kdqp.qp.problem import QuadraticProgram, StepContext, build_qp
from kdqp.qp.solve import QPSolution, available_backends
from kdqp.qp.solve import solve as solve_qp

__all__ = ["QPSolution", "QuadraticProgram", "StepContext", "available_backends", "build_qp",
           "solve_qp"]
