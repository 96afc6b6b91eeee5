"""``/v1/robots``: the shipped robot models, as request fragments."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from kdqp import models
from kdqp.schemas import RobotSpec
from kdqp.service.deps import require_token
from kdqp.service.errors import ApiError
from kdqp.service.views import ERRORS, NOT_FOUND, RobotsView

router = APIRouter(prefix="/v1/robots", tags=["robots"], dependencies=[Depends(require_token)])


@router.get("", response_model=RobotsView, responses=ERRORS)
async def robots() -> dict[str, Any]:
    """Names of the shipped robot models."""
    return {"robots": models.names()}


@router.get("/{name}", response_model=RobotSpec, responses=NOT_FOUND)
async def robot(name: str) -> Response:
    """A shipped robot model as a request fragment (``robots[i]`` of a plan request)."""
    if name not in models.names():
        raise ApiError(404, "NotFound", f"unknown robot model; shipped: {models.names()}",
                       field="name")
    spec = models.load(name)
    return Response(spec.model_dump_json(exclude_none=True), media_type="application/json")
