"""The collision C module of the process-wide kernels choice (a shim over :mod:`kdqp.kernels`).

The choice between numpy and the C kernels belongs to :mod:`kdqp.kernels` (README, "What
runs in C"); a :class:`~kdqp.collision.model.CollisionModel` resolves it once when built
(its ``kernels`` argument) and exposes the C module it chose as
:attr:`~kdqp.collision.model.CollisionModel.native`. :func:`kernels` is the process-wide
choice's module, for callers that hold no model.
"""

from __future__ import annotations

from types import ModuleType

from kdqp import kernels as _kernels


def available() -> bool:
    """Whether the C extensions are built and importable."""
    return _kernels.available()


def kernels() -> ModuleType | None:
    """The C module ``kdqp.collision._native`` when the process-wide choice is native,
    else None (the numpy path)."""
    return _kernels.default_collision_extension()
