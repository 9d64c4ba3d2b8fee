"""Concept subsets for the debugging experiment, and attribution from their scores.

The paper evaluates the policy with the scene described only by subsets of the concepts and looks
for concepts whose presence changes performance. All subsets of n concepts are 2^n - 1 closed-loop
evaluations, so `enumerate_subsets` is exhaustive only while that fits the budget; otherwise it
uses a budgeted design (the full set, every singleton, every leave-one-out, then seeded random
subsets stratified by size). From the (subset -> score) results, `paired_effects` gives each
concept's mean gain when it joins a scored subset that lacks it, `marginal_effects` its mean score
with it minus without it (fair only when the empty subset is scored), and `shapley_values` its
Shapley value: exact when
every subset has a score, otherwise the Shapley-kernel weighted least-squares estimate (KernelSHAP),
which is exact for additive games and agrees with the exact value when all subsets are present.

The empty subset ("describe the scene by nothing") cannot be run, so Shapley values take its score
as `empty_value` (for instance the score of a policy fed constant features) unless results have it.
"""

from __future__ import annotations

import math
import random
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from itertools import combinations
from numbers import Real
from typing import Literal

import numpy as np

MAX_EXHAUSTIVE_CONCEPTS = 16  # 65 535 subsets: the most `budget=None` will enumerate
Subset = tuple[str, ...]
Results = Mapping[Collection[str], float] | Iterable[tuple[Collection[str], float]]


def _validate_concepts(concepts: Sequence[str]) -> tuple[str, ...]:
    if isinstance(concepts, str) or not isinstance(concepts, Sequence) or not concepts:
        raise ValueError(f"concepts must be a non-empty list of strings, got {concepts!r}")
    concepts = tuple(concepts)
    if not all(isinstance(c, str) and c for c in concepts):
        raise ValueError(f"concepts must contain non-empty strings only, got {concepts!r}")
    if len(set(concepts)) != len(concepts):
        raise ValueError(f"concepts must not repeat, got {concepts!r}")
    return concepts


def _subset(concepts: tuple[str, ...], mask: int) -> Subset:
    return tuple(c for i, c in enumerate(concepts) if mask >> i & 1)


def design_size(n: int) -> int:
    """Subsets in the budgeted design's fixed part: the full set, n singletons, n leave-one-outs."""
    return 2 * n + 1 if n >= 3 else 2**n - 1


def enumerate_subsets(
    concepts: Sequence[str], budget: int | None = None, seed: int = 0, include_empty: bool = False
) -> list[Subset]:
    """Subsets to evaluate, each a tuple in the order of `concepts`; deterministic under `seed`.

    Exhaustive (by size, then lexicographic by position) when `budget` is None and there are at most
    `MAX_EXHAUSTIVE_CONCEPTS` concepts, or when all subsets fit in `budget`. Otherwise the budgeted
    design: the full set, singletons, leave-one-outs, then distinct random subsets with a size drawn
    uniformly from the sizes not yet exhausted, until exactly `budget` subsets. `budget` counts the
    empty subset when `include_empty` is set.
    """
    concepts = _validate_concepts(concepts)
    n = len(concepts)
    empty = [()] if include_empty else []
    total = 2**n - 1 + len(empty)
    if budget is None:
        if n > MAX_EXHAUSTIVE_CONCEPTS:
            raise ValueError(
                f"budget is required for more than {MAX_EXHAUSTIVE_CONCEPTS} concepts (got {n}); "
                f"pass the number of subsets to evaluate"
            )
        budget = total
    minimum = min(design_size(n) + len(empty), total)
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < minimum:
        what = "the full set, singletons and leave-one-outs" + (", the empty set" if empty else "")
        raise ValueError(
            f"budget must be an integer >= {minimum} for {n} concepts ({what}), or None for all subsets; "
            f"got {budget!r}"
        )
    if budget >= total:
        return empty + [subset for size in range(1, n + 1) for subset in combinations(concepts, size)]

    full = 2**n - 1
    chosen = dict.fromkeys([full, *(1 << i for i in range(n)), *(full ^ (1 << i) for i in range(n))])
    rng = random.Random(seed)
    taken_by_size = {k: 0 for k in range(2, n - 1)}
    while len(chosen) + len(empty) < budget:
        open_sizes = [k for k, taken in taken_by_size.items() if taken < math.comb(n, k)]
        size = rng.choice(open_sizes)
        mask = sum(1 << i for i in rng.sample(range(n), size))
        if mask not in chosen:
            chosen[mask] = None
            taken_by_size[size] += 1
    return empty + [_subset(concepts, m) for m in chosen]


def _scores_by_mask(results: Results, concepts: tuple[str, ...]) -> dict[int, float]:
    position = {c: i for i, c in enumerate(concepts)}
    pairs = results.items() if isinstance(results, Mapping) else results
    scores: dict[int, float] = {}
    for subset, score in pairs:
        if isinstance(subset, str):
            raise ValueError(f"results keys must be collections of concepts, got the string {subset!r}")
        unknown = [c for c in subset if c not in position]
        if unknown:
            raise ValueError(f"results name concepts {unknown!r} that are not in concepts {list(concepts)!r}")
        if isinstance(score, bool) or not isinstance(score, Real) or not math.isfinite(score):
            raise ValueError(f"results scores must be finite numbers, got {score!r} for {tuple(subset)!r}")
        mask = sum(1 << position[c] for c in set(subset))
        if mask in scores:
            raise ValueError(
                f"results score the subset {_subset(concepts, mask)!r} twice; average repeats first"
            )
        scores[mask] = float(score)
    if not scores:
        raise ValueError("results must hold at least one (subset, score) pair")
    return scores


def marginal_effects(results: Results, concepts: Sequence[str]) -> dict[str, float | None]:
    """Per concept: mean score of the subsets with it minus the mean of those without it.

    None where every scored subset contains the concept, or none does (the effect is undefined).
    """
    concepts = _validate_concepts(concepts)
    scores = _scores_by_mask(results, concepts)
    masks = np.fromiter(scores, dtype=np.int64, count=len(scores))
    values = np.fromiter(scores.values(), dtype=np.float64, count=len(scores))
    effects: dict[str, float | None] = {}
    for i, concept in enumerate(concepts):
        has = (masks >> i & 1).astype(bool)
        effects[concept] = (
            float(values[has].mean() - values[~has].mean()) if has.any() and (~has).any() else None
        )
    return effects


def paired_effects(results: Results, concepts: Sequence[str]) -> dict[str, float | None]:
    """Per concept: the mean change in score when it joins a scored subset that lacks it, over every
    pair (S, S + concept) of scored subsets; None where no such pair was scored.

    Use this rather than `marginal_effects` when the empty subset has no score (it cannot be run: no
    concept is left to describe the scene). Without it, the "without" side misses its lowest subset
    and each concept is charged the others' summed effect / (2^n - 2): a concept that does nothing
    comes out negative. The paired mean is exact for additive scores, and every design
    `enumerate_subsets` makes has a pair per concept (each leave-one-out with the full set).
    """
    concepts = _validate_concepts(concepts)
    scores = _scores_by_mask(results, concepts)
    effects: dict[str, float | None] = {}
    for i, concept in enumerate(concepts):
        bit = 1 << i
        gains = [scores[m | bit] - v for m, v in scores.items() if not m & bit and m | bit in scores]
        effects[concept] = float(np.mean(gains)) if gains else None
    return effects


@dataclass(frozen=True)
class ShapleyEstimate:
    values: dict[str, float]
    exact: bool  # True: the closed-form sum over all subsets; False: the KernelSHAP estimate
    empty_value: float
    full_value: float
    subsets_used: int


def _exact_shapley(table: np.ndarray, n: int) -> np.ndarray:
    """phi_i = sum over S without i of |S|! (n - |S| - 1)! / n! * (v(S + i) - v(S))."""
    masks = np.arange(2**n)
    sizes = np.array([int(m).bit_count() for m in masks])
    weight = np.array([math.factorial(s) * math.factorial(n - s - 1) / math.factorial(n) for s in range(n)])
    phi = np.empty(n)
    for i in range(n):
        without = masks[(masks >> i & 1) == 0]
        phi[i] = np.sum(weight[sizes[without]] * (table[without | (1 << i)] - table[without]))
    return phi


def _kernel_shapley(scores: dict[int, float], n: int, empty: float, full: float) -> np.ndarray:
    """Shapley-kernel weighted least squares with the efficiency constraint sum(phi) = v(N) - v(0)."""
    if n == 1:
        return np.array([full - empty])
    rows = [m for m in scores if 0 < m < 2**n - 1]
    z = np.array([[m >> i & 1 for i in range(n)] for m in rows], dtype=np.float64).reshape(len(rows), n)
    sizes = z.sum(axis=1)
    kernel = (n - 1) / (np.array([math.comb(n, int(s)) for s in sizes]) * sizes * (n - sizes))
    y = np.array([scores[m] for m in rows]) - empty
    gain = full - empty
    # Substitute phi_n = gain - sum(phi_<n) to make the constraint exact, then solve for phi_<n.
    design = (z[:, :-1] - z[:, -1:]) * np.sqrt(kernel)[:, None]
    rhs = (y - z[:, -1] * gain) * np.sqrt(kernel)
    if np.linalg.matrix_rank(design) < n - 1:
        raise ValueError(
            "results do not determine Shapley values: add more subsets (the singletons and leave-one-outs "
            "of enumerate_subsets are enough)"
        )
    head = np.linalg.lstsq(design, rhs, rcond=None)[0]
    return np.append(head, gain - head.sum())


def shapley_values(
    results: Results,
    concepts: Sequence[str],
    empty_value: float | None = None,
    method: Literal["auto", "exact", "kernel"] = "auto",
) -> ShapleyEstimate:
    """Shapley value of each concept in the game v(S) = score with the scene described by S.

    Needs the full set's score and v(empty) (from results or `empty_value`). ``auto`` is exact when
    all 2^n subsets are scored and KernelSHAP otherwise; ``exact`` refuses missing subsets.
    """
    concepts = _validate_concepts(concepts)
    if method not in ("auto", "exact", "kernel"):
        raise ValueError(f"method must be 'auto', 'exact' or 'kernel', got {method!r}")
    n = len(concepts)
    scores = _scores_by_mask(results, concepts)
    if empty_value is not None:
        if (
            isinstance(empty_value, bool)
            or not isinstance(empty_value, Real)
            or not math.isfinite(empty_value)
        ):
            raise ValueError(f"empty_value must be a finite number or None, got {empty_value!r}")
        if 0 in scores and scores[0] != empty_value:
            raise ValueError(
                f"empty_value {empty_value} contradicts the empty subset's score {scores[0]} in results"
            )
        scores[0] = float(empty_value)
    if 0 not in scores:
        raise ValueError("empty_value is required: results hold no score for the empty subset")
    full = 2**n - 1
    if full not in scores:
        raise ValueError(f"results must score the full set {concepts!r}")
    complete = len(scores) == 2**n
    if method == "exact" and not complete:
        raise ValueError(f"method 'exact' needs all {2**n} subsets scored, got {len(scores)}; use 'auto'")
    if complete and method != "kernel":
        table = np.array([scores[m] for m in range(2**n)])
        phi, exact = _exact_shapley(table, n), True
    else:
        phi, exact = _kernel_shapley(scores, n, scores[0], scores[full]), False
    return ShapleyEstimate(
        dict(zip(concepts, phi.tolist(), strict=True)), exact, scores[0], scores[full], len(scores)
    )
