"""Take the scene's drift out of the features along directions named in words (session 21).

    python docs/policy/experiments/language_drift.py [--pairs "summer:winter" "day:night" ...]
        [--per-row] [--strength 1.0] [--scenario ID] [--trials 32] [--frames 64] [--threads 2]

`mini`'s image features drift out of distribution (the city's road: cosine 0.72 to ID road, session 6),
and that drift steers the shipped `ours` off its lane. The drift has a direction language can name:
the difference of the text features of "summer" and "winter", "day" and "night", "rural" and "urban"
lies at cosine 0.3-0.6 to the shift of the mean image feature between those conditions (384
dimensions, where unrelated directions sit near 0). This transform, in front of the shipped policy on
the model-selection seeds, removes from every frame the part of its mean feature's departure from
the ID mean (``--frames`` calibration frames of `bench.paper_cross_modal.CALIBRATION_SEED`) that lies
in the span of those text differences (orthonormalised), ``--strength`` times; ``--per-row``: the mean
and the correction per row of the token grid. An ID frame has no departure to remove, so ID should
keep its driving, and no scenario is told which condition it is. Here the gate and the obstacle head
read the corrected features too; `python -m da_engine.policy.drift` builds the per-row, strength-1
variant into a checkpoint whose gate and first pass read the raw ones (what session 21 measured as
the packaged form). An experiment, not part of the package.
"""

from __future__ import annotations

import argparse
import json

import torch
from torch.nn.functional import normalize

from bench.paper_cross_modal import CALIBRATION_SEED
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.drift import DEFAULT_PAIRS, drift_directions
from da_engine.policy.select import drive_on_selection_seeds
from da_engine.runtime import configure_cpu, tune_allocator
from da_engine.world.frames import sample_frames
from da_engine.world.scenario import ID_SCENARIO


class RemoveDrift:
    """A latent transform: f - strength * P (mean(f) - id_mean), P the projection on ``basis``'s span."""

    def __init__(self, basis: torch.Tensor, id_mean: torch.Tensor, per_row: bool, strength: float) -> None:
        self.basis, self.id_mean, self.per_row, self.strength = basis, id_mean, per_row, strength

    def __call__(self, features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        dims = (-2,) if self.per_row else (-3, -2)
        departure = features.mean(dims, keepdim=True) - self.id_mean
        along = (departure @ self.basis.T) @ self.basis
        return normalize(features - self.strength * along, dim=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS))
    parser.add_argument("--per-row", action="store_true")
    parser.add_argument("--strength", type=float, default=1.0)
    parser.add_argument("--scenario", default="ID")
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    configure_cpu(args.threads)
    tune_allocator()
    loaded = load_policy("ours")
    featurizer = loaded.featurizer(load_model(loaded.manifest["featurizer"]["model_id"]))
    height, width = loaded.frame_size
    frames = sample_frames([ID_SCENARIO], n=args.frames, seed=CALIBRATION_SEED, height=height, width=width)
    with torch.inference_mode():
        grids = featurizer(frames.rgb)
    id_mean = grids.mean((0, 2) if args.per_row else (0, 1, 2))
    id_mean = id_mean[:, None] if args.per_row else id_mean
    basis = drift_directions(featurizer.model, args.pairs)
    transform = RemoveDrift(basis, id_mean, args.per_row, args.strength)
    result = drive_on_selection_seeds(
        loaded.policy, featurizer, args.scenario, args.trials, loaded.frame_size, latent_transform=transform
    )
    (run,) = result.scenarios
    print(
        json.dumps(
            {
                "pairs": args.pairs,
                "per_row": args.per_row,
                "strength": args.strength,
                "scenario": run.scenario,
                "trials": args.trials,
                "soft_success": round(run.mean, 4),
                "failures_by_maneuver": run.failures_by_maneuver,
                "failures_by_reason": run.failures_by_reason,
            }
        )
    )


if __name__ == "__main__":
    main()
