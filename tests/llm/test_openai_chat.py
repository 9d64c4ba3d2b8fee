"""OpenAIChatLLM against a scripted fake server on loopback: fallbacks, repair, retries, deadline, cache."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from service.llm import (
    InMemoryCache,
    LLMDeadlineError,
    LLMHTTPError,
    LLMResponseError,
    LLMUnavailableError,
    OpenAIChatLLM,
    RuleBasedLLM,
    source_concepts,
    substitute,
)
from service.llm.openai_chat import retry_after_s

GOOD = json.dumps({"concepts": ["road", "tree", "Tree", "car & road"], "rationale": "rural"})
SLACK_S = 0.5  # thread start-up and scheduling on a shared 2-core machine


def client(server, **options) -> OpenAIChatLLM:
    defaults = {
        "timeout_s": 5.0,
        "deadline_s": 10.0,
        "max_retries": 2,
        "backoff_s": 0.01,
        "backoff_max_s": 0.05,
    }
    return OpenAIChatLLM(server.base_url, "fake-model", api_key="sk-test", **{**defaults, **options})


def test_json_schema_answer_is_validated_and_request_is_deterministic(fake_server, scenario):
    fake_server.script({"content": GOOD})
    with client(fake_server) as llm:
        result = source_concepts(llm, scenario, n=3)
    assert result.parsed.concepts == ["road", "tree", "car & road"]  # case-repeat dropped, first n kept
    assert result.raw == GOOD and not result.cached and result.model == "fake-model"
    [sent] = fake_server.requests
    assert sent["path"] == "/v1/chat/completions"
    assert sent["temperature"] == 0 and sent["seed"] == 0
    response_format = sent["response_format"]
    assert response_format["type"] == "json_schema" and response_format["json_schema"]["strict"] is True
    schema = response_format["json_schema"]["schema"]
    assert schema["additionalProperties"] is False and sorted(schema["required"]) == ["concepts", "rationale"]
    assert "rural" in sent["messages"][-1]["content"]


def test_unsupported_json_schema_falls_back_to_json_object_and_remembers(fake_server, scenario):
    unsupported = {
        "status": 400,
        "body": '{"error": {"message": "response_format json_schema is not supported"}}',
    }
    fake_server.script(unsupported, {"content": GOOD}, {"content": GOOD})
    with client(fake_server) as llm:
        source_concepts(llm, scenario, n=5)
        source_concepts(llm, {**scenario, "time": "night"}, n=5)
        assert llm.output_mode == "json_object"
    formats = [request.get("response_format", {}).get("type") for request in fake_server.requests]
    assert formats == ["json_schema", "json_object", "json_object"]


def test_prompt_only_mode_writes_the_schema_into_the_system_message(fake_server, scenario):
    unsupported = {"status": 400, "body": "response_format is unsupported by this server"}
    fake_server.script(unsupported, unsupported, {"content": "Sure! ```json\n" + GOOD + "\n```"})
    with client(fake_server) as llm:
        result = source_concepts(llm, scenario, n=5)
    last = fake_server.requests[-1]
    assert "response_format" not in last
    assert last["messages"][0]["role"] == "system" and '"concepts"' in last["messages"][0]["content"]
    assert [m["role"] for m in last["messages"]].count("system") == 1
    assert result.parsed.concepts[0] == "road"


def test_garbage_then_repaired_sends_back_the_validation_error(fake_server, scenario):
    too_long = json.dumps({"concepts": ["road", "a tree that is much longer than thirty characters"]})
    fake_server.script(
        {"content": "I think the scene has trees."}, {"content": too_long}, then={"content": GOOD}
    )
    with client(fake_server) as llm:
        with pytest.raises(
            LLMResponseError, match=r"after one repair turn.*concepts\.1: String should have at most 30"
        ):
            source_concepts(llm, scenario, n=5)
        fake_server.script({"content": "no json here"}, {"content": GOOD})
        assert source_concepts(llm, scenario, n=5).parsed.concepts[0] == "road"
    repair = fake_server.requests[-1]["messages"]
    assert repair[-2] == {"role": "assistant", "content": "no json here"}
    assert repair[-1]["role"] == "user" and "no JSON object" in repair[-1]["content"]


def test_429_with_retry_after_is_honoured_then_succeeds(fake_server, scenario):
    fake_server.script(
        {"status": 429, "headers": {"Retry-After": "1"}, "body": "slow down"}, {"content": GOOD}
    )
    start = time.monotonic()
    with client(fake_server) as llm:
        result = source_concepts(llm, scenario, n=5)
    assert time.monotonic() - start >= 1.0
    assert result.parsed.concepts[0] == "road" and len(fake_server.requests) == 2


def test_always_500_gives_a_clear_error_after_all_attempts(fake_server, scenario):
    fake_server.script(then={"status": 500, "body": "upstream exploded"})
    with client(fake_server, max_retries=2) as llm, pytest.raises(LLMUnavailableError) as failure:
        source_concepts(llm, scenario, n=5)
    message = str(failure.value)
    assert len(fake_server.requests) == 3
    for part in (fake_server.base_url, "fake-model", "3 HTTP attempt(s)", "HTTP 500", "upstream exploded"):
        assert part in message


@pytest.mark.parametrize(
    "step", [{"hang_s": 30}, {"trickle_s": 0.8, "content": GOOD}], ids=["hang", "trickle"]
)
def test_silent_or_trickling_server_hits_the_deadline_not_a_hang(fake_server, scenario, step):
    fake_server.script(then=step)
    start = time.monotonic()
    with (
        client(fake_server, timeout_s=30.0, deadline_s=1.0) as llm,
        pytest.raises(LLMDeadlineError, match="1 s"),
    ):
        source_concepts(llm, scenario, n=5)
    assert time.monotonic() - start < 1.0 + SLACK_S


def test_retry_after_beyond_the_deadline_fails_at_once(fake_server, scenario):
    fake_server.script(then={"status": 503, "headers": {"Retry-After": "60"}, "body": "maintenance"})
    start = time.monotonic()
    with client(fake_server, deadline_s=5.0) as llm, pytest.raises(LLMDeadlineError, match="cannot wait 60"):
        source_concepts(llm, scenario, n=5)
    assert time.monotonic() - start < 1.0


def test_cache_hit_sends_no_request_and_keys_match_the_stub(fake_server, scenario):
    cache = InMemoryCache()
    fake_server.script({"content": GOOD})
    with client(fake_server, cache=cache) as llm:
        first = source_concepts(llm, scenario, n=5)
        second = source_concepts(llm, scenario, n=5)
    assert len(fake_server.requests) == 1 and len(cache) == 1
    assert not first.cached and second.cached and second.parsed == first.parsed and second.raw == GOOD
    stored = cache.get(first.cache_key)
    assert stored is not None and stored.request["template"] == {"name": "source_concepts", "version": 1}

    # Same key form: a server that calls itself "rule-based-stub" would share the stub's cache entries.
    fake_server.script({"content": GOOD})
    with OpenAIChatLLM(fake_server.base_url, "rule-based-stub", backoff_s=0.01) as impostor:
        assert (
            source_concepts(impostor, scenario, 5).cache_key
            == source_concepts(RuleBasedLLM(), scenario, 5).cache_key
        )


def test_non_retryable_status_and_non_completion_bodies_fail_fast(fake_server, scenario):
    fake_server.script({"status": 401, "body": '{"error": "bad key"}'}, {"body": "<html>welcome</html>"})
    with client(fake_server) as llm:
        with pytest.raises(LLMHTTPError, match="api_key") as refused:
            source_concepts(llm, scenario, n=5)
        assert refused.value.status == 401
        with pytest.raises(LLMResponseError, match="not a chat completion.*welcome.*/v1"):
            source_concepts(llm, scenario, n=5)
    assert len(fake_server.requests) == 2


def test_nothing_listening_is_retried_then_reported(scenario):
    llm = OpenAIChatLLM("http://127.0.0.1:9/v1", "m", max_retries=1, backoff_s=0.01)
    with llm, pytest.raises(LLMUnavailableError, match="ConnectError.*2 HTTP attempt"):
        source_concepts(llm, scenario, n=5)


def test_candidates_become_an_enum_the_server_must_obey(fake_server, scenario):
    outside = json.dumps({"concept": "car", "substitute": "spaceship", "rationale": None})
    inside = json.dumps({"concept": "car", "substitute": "deer", "rationale": "rural road"})
    fake_server.script({"content": outside}, {"content": inside})
    with client(fake_server) as llm:
        result = substitute(llm, "car", scenario, candidates=["deer", "cow"])
    assert result.parsed.substitute == "deer"
    sent_schema = fake_server.requests[0]["response_format"]["json_schema"]["schema"]
    assert sent_schema["properties"]["substitute"]["enum"] == ["deer", "cow"]


def test_constructor_and_retry_after_validation():
    with pytest.raises(ValueError, match="base_url"):
        OpenAIChatLLM("localhost:8000", "m")
    with pytest.raises(ValueError, match="deadline_s"):
        OpenAIChatLLM("http://x/v1", "m", deadline_s=0)
    with pytest.raises(ValueError, match="max_retries"):
        OpenAIChatLLM("http://x/v1", "m", max_retries=-1)
    assert retry_after_s(httpx.Headers({"retry-after-ms": "250", "retry-after": "9"})) == 0.25
    assert retry_after_s(httpx.Headers({"retry-after": "Wed, 21 Oct 2015 07:28:00 GMT"})) == 0.0
    assert retry_after_s(httpx.Headers({"retry-after": "soon"})) is None
