"""Concept filtering, subset designs and attribution (marginal effects, Shapley values)."""

from __future__ import annotations

import math

import pytest
import torch

from da_engine.analysis import (
    MAX_EXHAUSTIVE_CONCEPTS,
    ConceptFilterConfig,
    Removal,
    count_matches,
    design_size,
    enumerate_subsets,
    filter_concepts,
    marginal_effects,
    paired_effects,
    shapley_values,
)
from da_engine.latent import ConceptBank

torch.set_num_threads(1)
D = 6


def direction(axis: int, lean: int | None = None, amount: float = 0.0) -> torch.Tensor:
    """Unit vector along `axis`, leaning towards `lean` so the cosine to it is `amount`."""
    vector = torch.zeros(D, dtype=torch.float64)
    vector[axis] = math.sqrt(1 - amount**2)
    if lean is not None:
        vector[lean] = amount
    return vector


VECTORS = {
    "car": direction(0),
    "automobile": direction(1, lean=0, amount=0.95),  # cosine 0.95 to car
    "vehicle": direction(1, lean=0, amount=0.5),
    "tree": direction(2),
    "dirt road": direction(3, lean=4, amount=0.9),  # cosine 0.9 to the scene name
    "sky": direction(5),
    "a very long concept description here": direction(2),
    "rural road": direction(4),
}


def embed(texts: list[str]) -> torch.Tensor:
    return torch.stack([VECTORS[t.casefold()] * 3.0 for t in texts])  # unnormalised on purpose


def test_filter_reports_each_removal_with_its_reason() -> None:
    concepts = ["car", "automobile", "a very long concept description here", "tree", "dirt road", "vehicle"]
    result = filter_concepts(concepts, embed, class_names=["rural road"])
    assert result.kept == ("car", "tree", "vehicle")
    reasons = {r.concept: r.reason for r in result.removed}
    assert reasons == {
        "automobile": "near_duplicate",
        "a very long concept description here": "too_long",
        "dirt road": "close_to_class",
    }
    assert all(isinstance(r, Removal) and r.detail for r in result.removed)
    assert "'car'" in next(r.detail for r in result.removed if r.concept == "automobile")


def test_filter_thresholds_are_parameters() -> None:
    concepts = ["car", "automobile", "dirt road", "a very long concept description here"]
    loose = ConceptFilterConfig(max_length=40, duplicate_similarity=0.96, class_similarity=0.91)
    assert filter_concepts(concepts, embed, ["rural road"], config=loose).kept == tuple(concepts)
    strict = ConceptFilterConfig(duplicate_similarity=0.45)
    assert filter_concepts(["car", "vehicle"], embed, config=strict).kept == ("car",)


def test_filter_match_counts_and_exact_duplicates() -> None:
    result = filter_concepts(
        ["car", "sky", "tree", "Car"], embed, match_counts={"car": 5, "sky": 0, "tree": 2, "Car": 3}
    )
    assert result.kept == ("car", "tree")
    assert [(r.concept, r.reason) for r in result.removed] == [
        ("sky", "never_matched"),
        ("Car", "near_duplicate"),
    ]
    assert "same text" in result.removed[1].detail
    counts = {"car": 5, "tree": 2}
    assert filter_concepts(
        ["car", "tree"], embed, match_counts=counts, config=ConceptFilterConfig(min_matches=3)
    ).kept == ("car",)


def test_a_removed_concept_does_not_knock_out_its_duplicate() -> None:
    # automobile's twin car is dropped as never matched, so automobile is no longer a duplicate.
    result = filter_concepts(["car", "automobile"], embed, match_counts={"car": 0, "automobile": 4})
    assert result.kept == ("automobile",)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"concepts": []}, "concepts"),
        ({"concepts": "car"}, "concepts"),
        ({"concepts": ["car", " "]}, "non-blank"),
        ({"concepts": ["car"], "class_names": "rural road"}, "class_names"),
        ({"concepts": ["car", "tree"], "match_counts": {"car": 1}}, "missing"),
        ({"concepts": ["car"], "embed": lambda texts: torch.zeros(3, D)}, "embed"),
    ],
)
def test_filter_bad_input(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        filter_concepts(**{"embed": embed, **kwargs})


@pytest.mark.parametrize(
    ("field", "value"),
    [("max_length", 0), ("min_matches", 1.5), ("duplicate_similarity", 1.2), ("class_similarity", math.nan)],
)
def test_filter_config_rejects_bad_thresholds(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        ConceptFilterConfig(**{field: value})


def test_count_matches_counts_best_matches_above_threshold() -> None:
    bank = ConceptBank(("car", "tree", "sky"), torch.eye(D)[[0, 2, 5]], "fake")
    features = torch.nn.functional.normalize(
        torch.eye(D)[[0, 0, 2, 1]] + torch.eye(D)[[2, 1, 1, 0]] * 0.1, dim=-1
    )
    assert count_matches(features, bank) == {"car": 3, "tree": 1, "sky": 0}
    assert count_matches(features, bank, threshold=0.5) == {"car": 2, "tree": 1, "sky": 0}
    with pytest.raises(ValueError, match="threshold"):
        count_matches(features, bank, threshold=-1.0)


# --- subsets ------------------------------------------------------------------------------------

CONCEPTS = ("car", "road", "tree", "sky", "dark", "car & road")


def test_exhaustive_enumeration_counts_and_order() -> None:
    subsets = enumerate_subsets(CONCEPTS[:4])
    assert len(subsets) == 15 and len(set(subsets)) == 15
    assert subsets[:5] == [("car",), ("road",), ("tree",), ("sky",), ("car", "road")]
    assert subsets[-1] == CONCEPTS[:4]
    with_empty = enumerate_subsets(CONCEPTS[:4], include_empty=True)
    assert with_empty[0] == () and len(with_empty) == 16
    assert enumerate_subsets(CONCEPTS[:4], budget=100) == subsets


def test_budgeted_design_has_the_fixed_part_and_is_seeded() -> None:
    subsets = enumerate_subsets(CONCEPTS, budget=30, seed=1)
    assert len(subsets) == 30 and len(set(subsets)) == 30 and design_size(6) == 13
    fixed = [CONCEPTS, *((c,) for c in CONCEPTS), *(tuple(x for x in CONCEPTS if x != c) for c in CONCEPTS)]
    assert subsets[:13] == fixed
    assert all(2 <= len(s) <= 4 for s in subsets[13:])
    assert all(list(s) == sorted(s, key=CONCEPTS.index) for s in subsets)
    assert enumerate_subsets(CONCEPTS, budget=30, seed=1) == subsets
    assert enumerate_subsets(CONCEPTS, budget=30, seed=2) != subsets
    # A budget one short of exhaustive must still terminate with distinct subsets.
    assert len(set(enumerate_subsets(CONCEPTS, budget=62, seed=0))) == 62
    assert len(enumerate_subsets(CONCEPTS, budget=20, include_empty=True)) == 20


@pytest.mark.parametrize(
    ("concepts", "kwargs", "needle"),
    [
        (CONCEPTS, {"budget": 12}, "budget must be an integer >= 13"),
        (CONCEPTS, {"budget": 13, "include_empty": True}, ">= 14"),
        (CONCEPTS, {"budget": 20.0}, "budget"),
        (tuple(f"c{i}" for i in range(MAX_EXHAUSTIVE_CONCEPTS + 1)), {}, "budget is required"),
        (("car", "car"), {}, "repeat"),
        ((), {}, "non-empty"),
    ],
)
def test_enumeration_bad_input(concepts: tuple[str, ...], kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        enumerate_subsets(concepts, **kwargs)


# --- attribution --------------------------------------------------------------------------------

WEIGHTS = {"car": 0.1, "road": 0.3, "tree": -0.05, "sky": 0.0, "dark": 0.2}
BASE = 0.25


def additive(subset: tuple[str, ...]) -> float:
    return BASE + sum(WEIGHTS[c] for c in subset)


def test_shapley_exact_on_an_additive_game() -> None:
    concepts = tuple(WEIGHTS)
    results = {s: additive(s) for s in enumerate_subsets(concepts)}
    estimate = shapley_values(results, concepts, empty_value=BASE)
    assert estimate.exact and estimate.subsets_used == 32
    assert estimate.values == pytest.approx(WEIGHTS, abs=1e-12)
    assert estimate.empty_value == BASE and estimate.full_value == pytest.approx(additive(concepts))


def test_shapley_exact_on_a_pure_interaction() -> None:
    # The paper's "car & road" story: only the pair matters, so each gets half; the dummy gets 0.
    results = {
        s: float({"car", "road"} <= set(s))
        for s in enumerate_subsets(["car", "road", "sky"], include_empty=True)
    }
    values = shapley_values(results, ["car", "road", "sky"]).values
    assert values == pytest.approx({"car": 0.5, "road": 0.5, "sky": 0.0}, abs=1e-12)


def test_kernel_estimate_matches_exact_with_all_subsets_and_is_efficient_otherwise() -> None:
    concepts = CONCEPTS[:5]
    g = torch.Generator().manual_seed(0)
    table = {s: float(torch.rand((), generator=g)) for s in enumerate_subsets(concepts, include_empty=True)}
    exact = shapley_values(table, concepts)
    kernel = shapley_values(table, concepts, method="kernel")
    assert exact.exact and not kernel.exact
    assert list(kernel.values.values()) == pytest.approx(list(exact.values.values()), abs=1e-9)
    partial = {s: table[s] for s in enumerate_subsets(concepts, budget=16, seed=3)}
    estimate = shapley_values(partial, concepts, empty_value=table[()])
    assert not estimate.exact and estimate.subsets_used == 17
    assert sum(estimate.values.values()) == pytest.approx(table[concepts] - table[()], abs=1e-12)


def test_kernel_estimate_is_exact_for_additive_games_on_the_budgeted_design() -> None:
    concepts = tuple(WEIGHTS)
    results = [(s, additive(s)) for s in enumerate_subsets(concepts, budget=design_size(5), seed=0)]
    estimate = shapley_values(results, concepts, empty_value=BASE)
    assert not estimate.exact
    assert estimate.values == pytest.approx(WEIGHTS, abs=1e-9)


def test_marginal_effects() -> None:
    concepts = tuple(WEIGHTS)
    every = {s: additive(s) for s in enumerate_subsets(concepts, include_empty=True)}
    assert marginal_effects(every, concepts) == pytest.approx(WEIGHTS, abs=1e-12)
    results = {("car",): 0.2, ("car", "road"): 0.6, ("car", "road", "sky"): 0.9}
    effects = marginal_effects(results, ["car", "road", "sky", "dark"])
    assert effects["car"] is None and effects["dark"] is None
    assert effects["road"] == pytest.approx(0.75 - 0.2) and effects["sky"] == pytest.approx(0.9 - 0.4)


def test_paired_effects_need_no_empty_subset() -> None:
    concepts = tuple(WEIGHTS)
    without_empty = {s: additive(s) for s in enumerate_subsets(concepts)}
    assert paired_effects(without_empty, concepts) == pytest.approx(WEIGHTS, abs=1e-12)
    biased = marginal_effects(without_empty, concepts)  # what the paired mean is there to avoid
    assert any(abs(biased[c] - WEIGHTS[c]) > 0.01 for c in concepts)
    design = enumerate_subsets(concepts, budget=2 * len(concepts) + 1)  # full, singletons, leave-one-outs
    assert paired_effects({s: additive(s) for s in design}, concepts) == pytest.approx(WEIGHTS, abs=1e-12)
    only_full = {concepts: 0.9}
    assert paired_effects(only_full, concepts) == dict.fromkeys(concepts)  # no pair: undefined
    with pytest.raises(ValueError, match="not in concepts"):
        paired_effects({("deer",): 1.0}, ["car"])


@pytest.mark.parametrize(
    ("results", "kwargs", "needle"),
    [
        ({("car",): 0.1, ("car", "road"): 0.4}, {}, "empty_value is required"),
        ({("car",): 0.1}, {"empty_value": 0.0}, "full set"),
        ({(): 0.1, ("car", "road"): 0.4}, {"empty_value": 0.0}, "contradicts"),
        ({("car", "road"): 0.4, ("road", "car"): 0.5}, {}, "twice"),
        ({("car", "deer"): 0.4}, {}, "not in concepts"),
        ({("car", "road"): math.nan}, {}, "finite"),
        ({"car": 0.4}, {}, "string"),
        ({}, {}, "at least one"),
        ({("car",): 0.1, ("car", "road"): 0.4}, {"empty_value": 0.0, "method": "exact"}, "all 4"),
        ({("car", "road"): 0.4}, {"empty_value": 0.0, "method": "banzhaf"}, "method"),
        ({("car", "road"): 0.4}, {"empty_value": math.inf}, "empty_value"),
    ],
)
def test_attribution_bad_input(results: dict, kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        shapley_values(results, ["car", "road"], **kwargs)


def test_kernel_refuses_an_underdetermined_design() -> None:
    concepts = ["car", "road", "sky"]
    with pytest.raises(ValueError, match="do not determine"):
        shapley_values({("car",): 0.2, tuple(concepts): 0.9}, concepts, empty_value=0.0)


def test_marginal_effects_bad_input() -> None:
    with pytest.raises(ValueError, match="not in concepts"):
        marginal_effects({("deer",): 1.0}, ["car"])
