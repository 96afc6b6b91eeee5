"""``/v1/fk`` and ``/v1/ik``: forward and inverse kinematics of one robot
(:mod:`kdqp.kinematics_api`), to choose grasps and start configurations."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from kdqp.kinematics_api import FKRequest, FKResult, IKRequest, IKResult, fk, ik
from kdqp.service.deps import require_token
from kdqp.service.views import ERRORS

router = APIRouter(prefix="/v1", tags=["kinematics"], dependencies=[Depends(require_token)])


@router.post("/fk", response_model=FKResult, responses=ERRORS)
def forward(body: FKRequest) -> FKResult:
    """Tool pose (world frame) of a robot at joint values ``q``; 422 on invalid input."""
    return FKResult(tool=fk(body.robot, body.q))


@router.post("/ik", response_model=IKResult, responses=ERRORS)
def inverse(body: IKRequest) -> IKResult:
    """Joint values within the limits placing the tool at ``tool`` (collisions not
    checked); 422 ``UnreachableError`` when no seed reaches it."""
    q = ik(body.robot, body.tool, body.seed, attempts=body.attempts)
    return IKResult(q=[float(x) for x in q])
