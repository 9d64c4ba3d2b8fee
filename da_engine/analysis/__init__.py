"""Analysis helpers for campaigns and experiments: concept filtering, subset designs, attribution, probe."""

from da_engine.analysis.concepts import (
    ConceptFilterConfig,
    FilterResult,
    Removal,
    count_matches,
    filter_concepts,
)
from da_engine.analysis.probe import (
    ProbeConfig,
    ProbeReport,
    anchor_centres,
    centre_distances,
    fit_centres,
    fit_probe,
    plot_coefficients,
    run_probe,
)
from da_engine.analysis.subsets import (
    MAX_EXHAUSTIVE_CONCEPTS,
    ShapleyEstimate,
    design_size,
    enumerate_subsets,
    marginal_effects,
    paired_effects,
    shapley_values,
)

__all__ = [
    "MAX_EXHAUSTIVE_CONCEPTS",
    "ConceptFilterConfig",
    "ProbeConfig",
    "ProbeReport",
    "FilterResult",
    "Removal",
    "ShapleyEstimate",
    "anchor_centres",
    "centre_distances",
    "count_matches",
    "design_size",
    "enumerate_subsets",
    "filter_concepts",
    "fit_centres",
    "fit_probe",
    "marginal_effects",
    "paired_effects",
    "plot_coefficients",
    "run_probe",
    "shapley_values",
]
