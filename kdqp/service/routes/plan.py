"""``POST /v1/plan``: a plan request in, the plan result out (blocking)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response

from kdqp.paper import paper_request
from kdqp.schemas import PlanResult
from kdqp.service import formats
from kdqp.service.admission import admit
from kdqp.service.deps import RequestIdDep, ServiceDep, require_token
from kdqp.service.errors import envelope
from kdqp.service.examples import with_examples
from kdqp.service.views import PLAN_ERRORS

router = APIRouter(prefix="/v1", tags=["plan"], dependencies=[Depends(require_token)])


def plan_body(description: str) -> dict[str, Any]:
    """OpenAPI ``requestBody`` of a route reading a plan request by hand."""
    return {"requestBody": {
        "required": True, "description": description,
        "content": {"application/json": {
            "schema": {"$ref": "#/components/schemas/PlanRequest"},
            "examples": {"paper": {
                "summary": "The paper's two Roboturbs carrying one part (dt = 0.01 s)",
                "value": paper_request()}}}}}}


@router.post("/plan", response_model=PlanResult | formats.ExportView,
             responses=with_examples({**PLAN_ERRORS, **formats.RESPONSES}),
             openapi_extra=plan_body("A plan request (kdqp.schemas.PlanRequest)."))
async def plan(request: Request, service: ServiceDep, rid: RequestIdDep,
               format: formats.FormatQuery = None, robot: formats.RobotQuery = None
               ) -> Response:
    """Plan joint trajectories (blocking until the plan is done)."""
    admitted, place = await admit(request, service.settings, service.pool.reserve,
                                  service.compilers, request_id=rid)
    answer = await service.run_while_connected(request, admitted, rid, place)
    if answer is None:  # the client left: nobody reads this
        return JSONResponse(envelope("ClientDisconnected", "the client disconnected"),
                            status_code=503)
    status, body = answer  # a view of the worker's message: sent as is, not copied
    if format is None or status != 200:
        return Response(body, status_code=status, media_type="application/json")
    return await formats.answer(status, bytes(body), format, robot)  # ?format= exported
