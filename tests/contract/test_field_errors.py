"""One naming of a validation error's field, for REST, gRPC and the CLI alike."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.api.faults import fault_for, request_validation_fault
from service.contract.errors import field_errors, field_path
from service.contract.schemas import PoraRequest
from tests.api.bodies import pora_body


def test_field_path_skips_validator_and_union_steps() -> None:
    assert field_path(("scene", "participants", 1, "function-after[check]", "track", "str")) == (
        "scene.participants[1].track"
    )
    assert field_path(()) == "body"


def test_a_model_check_names_its_sub_field_and_loses_pydantic_s_prefix() -> None:
    errs = field_errors([{"loc": ("scene",), "msg": "Value error, ego_id: no participant 'x'"}])
    assert errs == [{"field": "scene.ego_id", "message": "no participant 'x'"}]


def test_rest_and_a_parsed_body_name_the_same_field() -> None:
    body = pora_body(1)
    body["candidates"][0]["states"][0]["x"] = "nan"
    with pytest.raises(ValidationError) as info:
        PoraRequest.model_validate(body)
    parsed = fault_for(info.value).body
    fastapi_style = [{**e, "loc": ("body", *e["loc"])} for e in info.value.errors()]
    assert request_validation_fault(fastapi_style).body == parsed
    assert parsed.errors[0].field == "candidates[0].states[0].x"
