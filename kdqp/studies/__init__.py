"""Studies built on :func:`kdqp.batch`: many plans that answer one design question.

* :mod:`kdqp.studies.base_placement`: where should a robot's base go so that a task is
  feasible, clear of the fixtures and far from singularities and joint limits?
"""

from __future__ import annotations

from kdqp.studies.base_placement import Region, Score, base_placement, candidates

__all__ = ["Region", "Score", "base_placement", "candidates"]
