"""Analysis helpers for campaigns and experiments: concept filtering, subset designs, attribution."""

from da_engine.analysis.concepts import (
    ConceptFilterConfig,
    FilterResult,
    Removal,
    count_matches,
    filter_concepts,
)
from da_engine.analysis.subsets import (
    MAX_EXHAUSTIVE_CONCEPTS,
    ShapleyEstimate,
    design_size,
    enumerate_subsets,
    marginal_effects,
    shapley_values,
)

__all__ = [
    "MAX_EXHAUSTIVE_CONCEPTS",
    "ConceptFilterConfig",
    "FilterResult",
    "Removal",
    "ShapleyEstimate",
    "count_matches",
    "design_size",
    "enumerate_subsets",
    "filter_concepts",
    "marginal_effects",
    "shapley_values",
]
