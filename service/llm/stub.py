"""The rule-based stand-in for an LLM: deterministic, scenario-aware answers from `prompts/concepts.json`.

It is the default LLM (no network, no keys) and the tests' LLM. It takes the same path as a real model
(`LLM.complete`: same template, same cache-key form, same schema validation), answering from the
template's structured variables instead of the rendered text.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

import prompts
from service.llm.base import LLM, SCENARIO_KEYS, ChatRequest
from service.llm.cache import ResponseCache
from service.llm.schemas import MAX_CLUSTER_NAME_CHARS, MAX_CONCEPT_CHARS

FALLBACK_RULE = "*"


@dataclass(frozen=True)
class ConceptLists:
    """Concepts for every scenario (`always`) plus per facet value, e.g. by_facet["time"]["night"]."""

    always: tuple[str, ...]
    by_facet: Mapping[str, Mapping[str, tuple[str, ...]]]

    def for_scenario(self, scenario: Mapping[str, str], facet_order: Sequence[str]) -> list[tuple[str, ...]]:
        return [
            self.always if facet == "always" else self.by_facet.get(facet, {}).get(scenario[facet], ())
            for facet in facet_order
        ]


@dataclass(frozen=True)
class Knowledge:
    facets: Mapping[str, tuple[str, ...]]  # accepted values per scenario key
    facet_order: tuple[str, ...]  # "always" + scenario keys: the interleaving order of source concepts
    target_facet_order: tuple[str, ...]  # the same for target concepts
    source: ConceptLists
    targets: Mapping[str, ConceptLists]  # purpose -> candidates
    substitute_order: tuple[str, ...]  # which facet's rule decides first
    substitutes: Mapping[str, Mapping[str, tuple[str, ...]]]  # concept -> "facet=value" | "*" -> choices
    pair_margin: float  # a second concept joins a cluster's name when its score is this close to the top
    max_parts: int

    @classmethod
    def load(cls, path: Path | str) -> Knowledge:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise ValueError(f"knowledge_path={str(path)!r} is not a readable JSON file: {error}") from error
        return _parse_knowledge(data, str(path))

    def check_scenario(self, variables: Mapping[str, Any]) -> dict[str, str]:
        scenario = {key: variables[key] for key in SCENARIO_KEYS}
        for key, value in scenario.items():
            if value not in self.facets[key]:
                raise ValueError(
                    f"scenario {key}={value!r} is unknown to the rule-based LLM; "
                    f"accepted: {list(self.facets[key])}"
                )
        return scenario


class RuleBasedLLM(LLM):
    """Deterministic answers from concept knowledge; `model` is fixed so cached answers stay keyed apart."""

    model = "rule-based-stub"

    def __init__(
        self, knowledge_path: Path | str = prompts.KNOWLEDGE_PATH, cache: ResponseCache | None = None
    ):
        self.knowledge = Knowledge.load(knowledge_path)
        self.cache = cache

    def _generate(self, request: ChatRequest) -> tuple[str, BaseModel]:
        answer = getattr(self, f"_answer_{request.task}")(request.variables)
        raw = json.dumps(answer, ensure_ascii=False)
        return raw, request.schema.model_validate_json(raw)

    def _answer_source_concepts(self, variables: Mapping[str, Any]) -> dict[str, Any]:
        scenario = self.knowledge.check_scenario(variables)
        lists = self.knowledge.source.for_scenario(scenario, self.knowledge.facet_order)
        return {
            "concepts": _interleave(lists)[: variables["n"]],
            "rationale": f"rule-based: road basics, then {_describe(scenario)} cues, one facet at a time",
        }

    def _answer_target_concepts(self, variables: Mapping[str, Any]) -> dict[str, Any]:
        scenario = self.knowledge.check_scenario(variables)
        purpose = variables["purpose"]
        if purpose not in self.knowledge.targets:
            raise ValueError(
                f"purpose={purpose!r} is unknown to the rule-based LLM; "
                f"accepted: {sorted(self.knowledge.targets)}"
            )
        lists = self.knowledge.targets[purpose].for_scenario(scenario, self.knowledge.target_facet_order)
        return {
            "concepts": _interleave(lists)[: variables["n"]],
            "rationale": f"rule-based: {purpose} concepts plausible in a {_describe(scenario)} scenario",
        }

    def _answer_substitute(self, variables: Mapping[str, Any]) -> dict[str, Any]:
        scenario = self.knowledge.check_scenario(variables)
        concept = variables["concept"]
        candidates = variables["candidates"]
        rules = self.knowledge.substitutes.get(concept.casefold(), {})
        matched = [f"{facet}={scenario[facet]}" for facet in self.knowledge.substitute_order]
        preferred = [
            (
                f"{concept} -> {choice} when {rule}"
                if rule != FALLBACK_RULE
                else f"{concept} -> {choice} by default",
                choice,
            )
            for rule in [*matched, FALLBACK_RULE]
            for choice in rules.get(rule, ())
        ]
        # Without a rule for this concept, any non-drivable object plausible in the scene will do.
        nearby = self.knowledge.targets["non_drivable"].for_scenario(
            scenario, self.knowledge.target_facet_order
        )
        preferred += [
            (f"{choice} is a non-drivable object of this scene", choice) for choice in _interleave(nearby)
        ]
        if not isinstance(candidates, str):  # a tuple of allowed answers ("any" means free choice)
            preferred = [(why, choice) for why, choice in preferred if choice in candidates]
            preferred += [(f"{choice} is the first usable candidate", choice) for choice in candidates]
        usable = [(why, choice) for why, choice in preferred if choice.casefold() != concept.casefold()]
        why, choice = usable[0] if usable else ("the only candidate is the concept itself", concept)
        return {
            "concept": concept,
            "substitute": choice,
            "rationale": f"rule-based: {why} ({_describe(scenario)})",
        }

    def _answer_name_cluster(self, variables: Mapping[str, Any]) -> dict[str, Any]:
        concepts, scores = variables["concepts"], variables["scores"]
        parts = [concepts[0]]
        if scores is not None:
            close = [
                c
                for c, s in zip(concepts[1:], scores[1:], strict=True)
                if scores[0] - s <= self.knowledge.pair_margin
            ]
            parts += close[: self.knowledge.max_parts - 1]
        while len(name := " & ".join(part.title() for part in parts)) > MAX_CLUSTER_NAME_CHARS:
            parts.pop()
        why = "top match" if len(parts) == 1 else f"matches within {self.knowledge.pair_margin} of the top"
        return {"name": name, "rationale": f"rule-based: {why}"}


def _interleave(lists: Iterable[Sequence[str]]) -> list[str]:
    """Round-robin over the lists (first of each, then second of each, ...), first mention wins."""
    lists = list(lists)
    seen: set[str] = set()
    out = []
    for rank in range(max((len(items) for items in lists), default=0)):
        for items in lists:
            if rank < len(items) and items[rank].casefold() not in seen:
                seen.add(items[rank].casefold())
                out.append(items[rank])
    return out


def _describe(scenario: Mapping[str, str]) -> str:
    return " ".join(scenario[key] for key in SCENARIO_KEYS)


# --- knowledge file parsing: every problem names the file and the key ------------------------------


def _parse_knowledge(data: Any, where: str) -> Knowledge:
    section = _Section(data, where)
    facets = {key: section.concepts(f"facets.{key}") for key in SCENARIO_KEYS}
    facet_order, target_facet_order = section.concepts("facet_order"), section.concepts("target_facet_order")
    for name, order in (("facet_order", facet_order), ("target_facet_order", target_facet_order)):
        if sorted(order) != sorted(["always", *SCENARIO_KEYS]):
            raise ValueError(
                f"{where}: {name} must list 'always' and {list(SCENARIO_KEYS)}, got {list(order)}"
            )
    substitute_order = section.concepts("substitute_context_order")
    if sorted(substitute_order) != sorted(SCENARIO_KEYS):
        raise ValueError(f"{where}: substitute_context_order must list {list(SCENARIO_KEYS)}")
    targets = {purpose: section.lists(f"targets.{purpose}", facets) for purpose in section.get("targets")}
    if "non_drivable" not in targets:
        raise ValueError(f"{where}: targets must define 'non_drivable' (the substitute fallback)")
    substitutes = {
        concept.casefold(): {
            rule: section.concepts(f"substitutes.{concept}.{rule}")
            for rule in section.get(f"substitutes.{concept}")
        }
        for concept in section.get("substitutes")
    }
    for concept, rules in substitutes.items():
        for rule in rules:
            facet, _, value = rule.partition("=")
            if rule != FALLBACK_RULE and value not in facets.get(facet, ()):
                raise ValueError(
                    f"{where}: substitutes.{concept} has rule {rule!r}; use 'facet=value' or '*'"
                )
    pair_margin = section.get("cluster.pair_margin")
    max_parts = section.get("cluster.max_parts")
    if not isinstance(pair_margin, int | float) or pair_margin < 0:
        raise ValueError(f"{where}: cluster.pair_margin must be a number >= 0, got {pair_margin!r}")
    if isinstance(max_parts, bool) or not isinstance(max_parts, int) or max_parts < 1:
        raise ValueError(f"{where}: cluster.max_parts must be an integer >= 1, got {max_parts!r}")
    return Knowledge(
        facets=facets,
        facet_order=facet_order,
        target_facet_order=target_facet_order,
        source=section.lists("source", facets),
        targets=targets,
        substitute_order=substitute_order,
        substitutes=substitutes,
        pair_margin=float(pair_margin),
        max_parts=max_parts,
    )


@dataclass(frozen=True)
class _Section:
    data: Any
    where: str

    def get(self, dotted: str) -> Any:
        node = self.data
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ValueError(f"{self.where}: missing key {dotted!r}")
            node = node[part]
        return node

    def concepts(self, dotted: str) -> tuple[str, ...]:
        items = self.get(dotted)
        if not isinstance(items, list) or not all(
            isinstance(item, str) and 1 <= len(item.strip()) <= MAX_CONCEPT_CHARS for item in items
        ):
            raise ValueError(
                f"{self.where}: {dotted} must be a list of strings of 1..{MAX_CONCEPT_CHARS} chars"
            )
        return tuple(item.strip() for item in items)

    def lists(self, dotted: str, facets: Mapping[str, tuple[str, ...]]) -> ConceptLists:
        by_facet: dict[str, dict[str, tuple[str, ...]]] = {}
        for facet, values in self.get(dotted).items():
            if facet in ("always", "description"):  # description: the prompt's wording of a target purpose
                continue
            if facet not in facets or not isinstance(values, dict) or not set(values) <= set(facets[facet]):
                raise ValueError(f"{self.where}: {dotted}.{facet} must map values of {list(facets)} to lists")
            by_facet[facet] = {value: self.concepts(f"{dotted}.{facet}.{value}") for value in values}
        always = self.concepts(f"{dotted}.always") if "always" in self.get(dotted) else ()
        return ConceptLists(always=always, by_facet=by_facet)
