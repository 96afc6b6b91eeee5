"""Robot models: shipped models by name, and (where available) URDF and DH import.

Every model is a :class:`~kdqp.schemas.RobotSpec`, the same document as a request's
``robots[i]`` entry (``model_dump()`` gives its JSON).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from kdqp.errors import RequestError
from kdqp.models.iiwa import iiwa7
from kdqp.models.panda import panda
from kdqp.models.roboturb import roboturb
from kdqp.schemas import RobotSpec

#: Shipped models: name → factory ``(name=..., base=...) -> RobotSpec``.
MODELS: dict[str, Callable[..., RobotSpec]] = {"roboturb": roboturb, "panda": panda,
                                                "iiwa7": iiwa7}


def names() -> list[str]:
    """Names of the shipped models."""
    return sorted(MODELS)


def load(model: str, /, **kwargs: Any) -> RobotSpec:
    """A shipped model as a request fragment.

    Args:
        model: Model name (see :func:`names`).
        **kwargs: Passed to the model factory (``name`` of the robot, ``base``, ...).

    Raises:
        RequestError: unknown model name.
    """
    if model not in MODELS:
        raise RequestError("model", f"unknown robot model {model!r}; shipped: {names()}")
    kwargs.setdefault("name", model)
    return MODELS[model](**kwargs)


def from_urdf(text_or_path: str, base_link: str, tool_link: str, **kwargs: Any) -> RobotSpec:
    """Convert the URDF chain from ``base_link`` to ``tool_link`` (see :mod:`kdqp.models.urdf`)."""
    from kdqp.models.urdf import from_urdf as convert

    return convert(text_or_path, base_link, tool_link, **kwargs)


def load_urdf(path: str | os.PathLike[str], base_link: str, tool_link: str,
              **kwargs: Any) -> RobotSpec:
    """Read a URDF file and its meshes (user code only; see :mod:`kdqp.models.urdf`)."""
    from kdqp.models.urdf import load_urdf as read

    return read(path, base_link, tool_link, **kwargs)


__all__ = ["MODELS", "from_urdf", "iiwa7", "load", "load_urdf", "names", "panda", "roboturb"]
