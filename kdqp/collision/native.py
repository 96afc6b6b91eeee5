"""Switch between the C kernels of the collision phase and the numpy path.

The extension ``kdqp.collision._native`` (``kdqp/collision/_native.c``) is built with the
package when a C compiler is available; it computes the same as the numpy code of
:mod:`kdqp.collision.distance` (``swept_segments``, ``swept_box``, ``polish_pair`` for
cylinders against spheres, capsules, boxes and cylinders, the polytope cores of
box and mesh pairs, the closest point of a mesh) and
:class:`kdqp.collision.model.CollisionModel` (``place``, ``broad_phase``, ``distances``,
``rate_rows``) without numpy's per-call overhead on arrays of a few rows, to rounding
(≈1e-15 m). Without the extension, or with :data:`enabled` set to ``False``, everything
runs on numpy::

    from kdqp.collision import native
    native.enabled = False  # force the numpy path (e.g. to compare the two)
"""

from __future__ import annotations

import importlib
from types import ModuleType

_module: ModuleType | None
try:  # optional C path (built with the package when possible)
    _module = importlib.import_module("kdqp.collision._native")
except ImportError:  # pragma: no cover - the numpy path is the fallback
    _module = None

#: Whether the C extension is built and importable.
AVAILABLE = _module is not None
#: Use the C kernels when they are built (``False``: the numpy path everywhere).
enabled = AVAILABLE


def kernels() -> ModuleType | None:
    """The C kernels module, or ``None`` when the numpy path is to be used."""
    return _module if enabled else None
