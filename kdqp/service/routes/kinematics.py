"""``/v1/fk`` and ``/v1/ik``: forward and inverse kinematics of one robot
(:mod:`kdqp.kinematics_api`), to choose grasps and start configurations."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from kdqp.kinematics_api import FKRequest, FKResult, IKRequest, IKResult, fk, ik
from kdqp.service.deps import require_token
from kdqp.service.views import ERRORS, ErrorResponse

router = APIRouter(prefix="/v1", tags=["kinematics"], dependencies=[Depends(require_token)])

#: OpenAPI ``responses``: the service's error envelope, also for a 422.
RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERRORS, 422: {"model": ErrorResponse, "description": "Invalid input (RequestError), "
                    "or no joint values reach the pose (UnreachableError)."}}


@router.post("/fk", response_model=FKResult, responses=RESPONSES)
def forward(body: FKRequest) -> FKResult:
    """Tool pose (world frame) of a robot at joint values ``q``; 422 on invalid input."""
    return FKResult(tool=fk(body.robot, body.q))


@router.post("/ik", response_model=IKResult, responses=RESPONSES)
def inverse(body: IKRequest) -> IKResult:
    """Joint values within the limits placing the tool at ``tool`` (collisions not
    checked); 422 ``UnreachableError`` when no seed reaches it."""
    q = ik(body.robot, body.tool, body.seed, attempts=body.attempts)
    return IKResult(q=[float(x) for x in q])
