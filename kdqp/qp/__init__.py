"""Building (:mod:`kdqp.qp.problem`) and solving (:mod:`kdqp.qp.solve`) the step QP; the
terms it is built from are in :mod:`kdqp.terms`."""

from kdqp.qp.problem import QPBuilder, QuadraticProgram, build_qp
from kdqp.qp.solve import QPSolution, available_backends
from kdqp.qp.solve import solve as solve_qp

__all__ = ["QPBuilder", "QPSolution", "QuadraticProgram", "available_backends", "build_qp",
           "solve_qp"]
