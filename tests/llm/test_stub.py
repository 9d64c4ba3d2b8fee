"""The rule-based stub: deterministic, scenario-aware, and on the same request path as a real model."""

from __future__ import annotations

import json

import pytest

from service.llm import (
    InMemoryCache,
    LLMCacheError,
    RuleBasedLLM,
    name_cluster,
    source_concepts,
    substitute,
    target_concepts,
)
from service.llm.base import ChatRequest, cache_key


@pytest.fixture(scope="module")
def stub() -> RuleBasedLLM:
    return RuleBasedLLM()


def concepts(stub, scenario, n=20, **changes):
    return source_concepts(stub, {**scenario, **changes}, n).parsed.concepts


def test_same_question_same_answer_and_key_across_instances(stub, scenario):
    first, second = source_concepts(stub, scenario, 12), source_concepts(RuleBasedLLM(), scenario, 12)
    assert (
        first.raw == second.raw and first.cache_key == second.cache_key and first.model == "rule-based-stub"
    )
    assert len(first.parsed.concepts) == 12


def test_answers_follow_the_scenario(stub, scenario):
    day, night = concepts(stub, scenario), concepts(stub, scenario, time="night")
    assert "dark" in night and "dark" not in day
    assert "building" in concepts(stub, scenario, scene="urban") and "building" not in day
    assert "snow" in concepts(stub, scenario, season="winter") and "snow" not in day
    assert "wet road" in concepts(stub, scenario, weather="rain")
    # Every facet is represented early, so a small n still reflects the scenario.
    assert "dark" in concepts(stub, scenario, n=5, time="night")


def test_in_distribution_scenario_holds_the_papers_debugging_concepts(stub, scenario):
    assert {"car", "road", "tree", "sky", "car & road", "car exterior parts"} <= set(concepts(stub, scenario))


def test_scenario_dicts_may_carry_extra_keys(stub, scenario):
    assert concepts(stub, {**scenario, "seed": 3, "road_width_m": 7.0}) == concepts(stub, scenario)


def test_targets_are_non_drivable_objects_of_the_scene(stub, scenario):
    rural = target_concepts(stub, scenario, 6).parsed.concepts
    urban = target_concepts(stub, {**scenario, "scene": "urban"}, 6).parsed.concepts
    assert rural[0] == "deer" and "cow" in rural and "house" in urban and "deer" not in urban
    assert {"pedestrian", "traffic cone"} <= set(rural) & set(urban)
    assert "tractor" in target_concepts(stub, scenario, 10, purpose="obstacle").parsed.concepts


def test_substitute_depends_on_context(stub, scenario):
    urban = {**scenario, "scene": "urban"}
    assert substitute(stub, "tree", urban).parsed.substitute == "house"
    assert substitute(stub, "car", scenario).parsed.substitute == "deer"
    assert substitute(stub, "car", urban).parsed.substitute == "pedestrian"
    # No rule for the concept: a non-drivable object of this scene, never the concept itself.
    assert substitute(stub, "deer", {**scenario, "actor": "animal"}).parsed.substitute == "cow"
    assert substitute(stub, "lamp post", scenario).parsed.substitute == "deer"


def test_substitute_keeps_to_the_candidates(stub, scenario):
    assert substitute(stub, "car", scenario, ["house", "cow"]).parsed.substitute == "cow"
    assert substitute(stub, "tree", scenario, ["spaceship", "tree"]).parsed.substitute == "spaceship"
    with pytest.raises(ValueError, match="candidates"):
        substitute(stub, "car", scenario, "deer")


def test_cluster_name_joins_near_ties_only(stub):
    assert name_cluster(stub, ["road", "tree", "car"], [0.31, 0.30, 0.2]).parsed.name == "Road & Tree"
    assert name_cluster(stub, ["car", "road"], [0.35, 0.25]).parsed.name == "Car"
    assert name_cluster(stub, ["forest"]).parsed.name == "Forest"
    with pytest.raises(ValueError, match="scores must be a list of 2"):
        name_cluster(stub, ["car", "road"], [0.3])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda llm, sc: source_concepts(llm, {**sc, "season": "autumn"}, 5), r"season='autumn'.*'fall'"),
        (
            lambda llm, sc: source_concepts(llm, {**sc, "scene": "desert"}, 5),
            r"scene='desert'.*'rural', 'urban'",
        ),
        (lambda llm, sc: source_concepts(llm, {"scene": "rural"}, 5), r"lacks keys \['season'"),
        (lambda llm, sc: source_concepts(llm, sc, 0), r"n must be an integer in 1\.\.100"),
        (
            lambda llm, sc: target_concepts(llm, sc, 5, purpose="fun"),
            r"purpose must be one of \['non_drivable'",
        ),
        (lambda llm, sc: substitute(llm, "x" * 31, sc), r"concept='x+' is not a concept"),
        (lambda llm, sc: name_cluster(llm, []), r"len\(concepts\) must be an integer in 1\.\.20"),
        (lambda llm, sc: llm.complete("repair", {}, object), r"task must be one of"),
    ],
)
def test_bad_input_is_a_value_error_naming_the_parameter(stub, scenario, call, message):
    with pytest.raises(ValueError, match=message):
        call(stub, scenario)


def test_stub_answers_are_cached_like_any_model(scenario):
    cache = InMemoryCache()
    stub = RuleBasedLLM(cache=cache)
    first, second = source_concepts(stub, scenario, 8), source_concepts(stub, scenario, 8)
    assert not first.cached and second.cached and second.parsed == first.parsed
    stored = cache.get(first.cache_key)
    assert stored.model == "rule-based-stub" and stored.task == "source_concepts"
    assert cache_key(stored.request) == first.cache_key  # the stored request is what the key hashes


def test_corrupt_cache_entry_is_reported_not_returned(scenario):
    cache = InMemoryCache()
    key = source_concepts(RuleBasedLLM(), scenario, 8).cache_key
    cache.put(key, task="source_concepts", model="rule-based-stub", request={}, response="{}", latency_s=0.0)
    with pytest.raises(LLMCacheError, match=f"{key}.*delete that cache entry"):
        source_concepts(RuleBasedLLM(cache=cache), scenario, 8)


def test_every_knowledge_concept_fits_the_schema(stub):
    knowledge = stub.knowledge
    everything = [*knowledge.source.always, *knowledge.substitutes]
    for lists in [knowledge.source, *knowledge.targets.values()]:
        everything += [
            c for by_value in lists.by_facet.values() for items in by_value.values() for c in items
        ]
    assert all(1 <= len(concept) <= 30 for concept in everything)


def test_malformed_knowledge_names_the_file_and_key(tmp_path):
    from prompts import KNOWLEDGE_PATH

    data = json.loads(KNOWLEDGE_PATH.read_text())
    data["source"]["time"]["night"] = ["dark", "a very long description of the night sky"]
    path = tmp_path / "knowledge.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"knowledge\.json: source\.time\.night must be a list of strings"):
        RuleBasedLLM(knowledge_path=path)
    with pytest.raises(ValueError, match="not a readable JSON file"):
        RuleBasedLLM(knowledge_path=tmp_path / "missing.json")


def test_request_key_covers_model_template_messages_and_schema(scenario):
    from service.llm import ConceptList, SubstituteChoice

    messages = [{"role": "user", "content": "hi"}]
    base = ChatRequest("source_concepts", 1, {}, messages, ConceptList)
    keys = {
        cache_key(base.canonical("a")),
        cache_key(base.canonical("b")),
        cache_key(ChatRequest("source_concepts", 2, {}, messages, ConceptList).canonical("a")),
        cache_key(
            ChatRequest("source_concepts", 1, {}, [{"role": "user", "content": "ho"}], ConceptList).canonical(
                "a"
            )
        ),
        cache_key(ChatRequest("source_concepts", 1, {}, messages, SubstituteChoice).canonical("a")),
    }
    assert len(keys) == 5


def test_stub_knows_every_value_of_the_simulators_scenarios(stub):
    # The world's Scenario feeds campaigns via dataclasses.asdict; each of its values must be answerable.
    from dataclasses import asdict

    from da_engine.world import scenario as world

    values = {
        "scene": world.SCENES,
        "season": world.SEASONS,
        "weather": world.WEATHERS,
        "time": world.TIMES,
        "actor": world.ACTORS,
    }
    assert {key: set(accepted) for key, accepted in stub.knowledge.facets.items()} == {
        key: set(accepted) for key, accepted in values.items()
    }
    for label, row in world.PAPER_SCENARIOS.items():
        assert source_concepts(stub, asdict(row), 5).parsed.concepts, label
