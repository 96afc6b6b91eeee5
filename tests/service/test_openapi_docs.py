"""OpenAPI: every field of the request, result and kinematics schemas is described, and the
plan route shows ok, infeasible and 422 examples."""

from __future__ import annotations

import inspect
from typing import Any

import pydantic
import pytest

from kdqp import kinematics_api, schemas
from kdqp.schemas import PlanResult
from kdqp.service.app import create_app
from kdqp.service.routes import meta
from kdqp.service.settings import Settings


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    return meta.openapi_document(create_app(Settings()))


def _models(module: Any) -> set[str]:
    return {name for name, obj in vars(module).items()
            if inspect.isclass(obj) and issubclass(obj, pydantic.BaseModel)
            and obj.__module__ == module.__name__ and not name.startswith("_")}


def test_every_schema_property_is_described(doc: dict[str, Any]) -> None:
    components = doc["components"]["schemas"]
    ours = (_models(schemas) | _models(kinematics_api)) & set(components)
    assert {"PlanRequest", "PlanResult", "Diagnostics", "Pose", "RobotTrajectory",
            "IKSettings", "FKRequest"} <= ours
    missing = [f"{name}.{prop}" for name in sorted(ours)
               for prop, sub in components[name].get("properties", {}).items()
               if not sub.get("description")]
    assert missing == []
    assert "HTTPValidationError" not in components  # every 422 is the service's envelope


def test_plan_route_has_response_examples(doc: dict[str, Any]) -> None:
    responses = doc["paths"]["/v1/plan"]["post"]["responses"]
    examples = responses["200"]["content"]["application/json"]["examples"]
    assert {"ok", "infeasible"} <= set(examples)
    for name, example in examples.items():
        result = PlanResult.model_validate(example["value"])
        assert result.status == name
    infeasible = PlanResult.model_validate(examples["infeasible"]["value"])
    assert infeasible.failed_step is not None and len(infeasible.t) == len(
        infeasible.robots[0].q)
    invalid = responses["422"]["content"]["application/json"]["examples"]["invalid"]["value"]
    assert invalid["error"]["field"] == invalid["error"]["errors"][0]["field"]
