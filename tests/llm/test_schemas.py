"""Response schemas: field-naming validation errors, normalisation, and the strict-mode JSON schema."""

from __future__ import annotations

import json

import pytest
from pydantic import BaseModel, Field, ValidationError

from service.llm import ClusterName, ConceptList, SubstituteChoice
from service.llm.base import describe_error, parse_reply
from service.llm.schemas import strict_json_schema


@pytest.mark.parametrize(
    ("schema", "data", "field"),
    [
        (ConceptList, {"concepts": ["road", "x" * 31]}, "concepts.1"),
        (ConceptList, {"concepts": ["road", "   "]}, "concepts.1"),
        (ConceptList, {"concepts": "road"}, "concepts"),
        (ConceptList, {"concepts": []}, "concepts"),
        (SubstituteChoice, {"concept": "tree"}, "substitute"),
        (ClusterName, {"name": "n" * 41}, "name"),
    ],
)
def test_validation_errors_name_the_field(schema, data, field):
    with pytest.raises(ValidationError) as failure:
        schema.model_validate(data)
    assert describe_error(failure.value).startswith(f"{field}: ")


def test_concepts_are_stripped_and_case_repeats_dropped_in_order():
    parsed = ConceptList.model_validate({"concepts": [" Car & Road ", "tree", "car & road", "TREE", "sky"]})
    assert parsed.concepts == ["Car & Road", "tree", "sky"] and parsed.rationale is None


def test_parse_reply_tolerates_fences_and_prose_but_not_missing_json():
    reply = 'Here you go:\n```json\n{"name": "Road & Tree", "rationale": "both"}\n```'
    assert parse_reply(reply, ClusterName).name == "Road & Tree"
    with pytest.raises(ValueError, match="no JSON object"):
        parse_reply("Road and trees, I think.", ClusterName)


def test_strict_schema_requires_every_property_and_drops_unsupported_keywords():
    schema = strict_json_schema(ConceptList)
    assert schema["additionalProperties"] is False
    assert sorted(schema["required"]) == ["concepts", "rationale"]
    text = json.dumps(schema)
    assert "maxLength" not in text and "minLength" not in text and '"default"' not in text
    assert (
        ConceptList.model_json_schema()["properties"]["concepts"]["items"]["maxLength"] == 30
    )  # still local


def test_strict_schema_keeps_properties_named_like_keywords():
    class Odd(BaseModel):
        pattern: str = Field(max_length=5)
        default: int = 0

    schema = strict_json_schema(Odd)
    assert sorted(schema["properties"]) == ["default", "pattern"] and sorted(schema["required"]) == sorted(
        ["default", "pattern"]
    )
    assert "maxLength" not in schema["properties"]["pattern"]
