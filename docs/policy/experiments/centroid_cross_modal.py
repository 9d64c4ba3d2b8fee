"""Is the cross-modal miss the modality gap or the loss of detail? (session 20)

    python docs/policy/experiments/centroid_cross_modal.py [--replace-with text|centroid|gap]
        [--per-position] [--concepts WORD ...] [--margin M] [--keep-flagged P] [--rows R ...]
        [--shift frame|row] [--only-scene rural|urban] [--scenario ID] [--trials 32] [--frames 64]

Drives the shipped `ours` on the model-selection seeds with every patch replaced by one vector per
concept of the cross-modal bench's bank (`bench.paper_common.SCENE_CONCEPTS`), the concept a patch
best matches by text as in the paper's threshold null. ``text``: the concept's text feature (the
bench's null row). ``centroid``: the mean image feature (L2-normalised) of the patches of
calibration frames (`bench.paper_cross_modal.CALIBRATION_SEED`, ID) that best match the concept,
so the substitute sits where that concept's image features sit and no modality gap is left; a
concept no calibration patch matches gets the ``gap`` vector. ``gap``: the text feature shifted by
the mean image feature minus the mean text feature, normalised. ``--per-position``: centroids of
each (grid position, concept) pair instead (the global centroid where no calibration patch at that
position matches the concept), so the substitute also keeps what a patch's place in the grid adds.
``--concepts``: replace only patches matching these (e.g. ``road``: read the city's road as ID road);
``--margin``: only patches whose best concept beats the second by more than M (the gate's 0.02);
``--keep-flagged``: never patches the policy's obstacle head flags above P on the raw features;
``--rows``: only these rows of the token grid (the frame's rows first, then the fovea's).
``--shift frame|row`` (session 21): instead of replacing the chosen patches, move them by one offset
per frame (or per grid row), the mean of substitute minus feature over them, and renormalise.
``--flags-from-raw`` (session 21): the policy's first pass (its obstacle flags) reads the raw features,
only its driving pass the transformed ones; ``--unflag WORD ...``: patches best matching these words
are never flagged (nor kept from the gate).
``--only-scene urban`` (session 23): edit only the frames `mini` itself calls a city, zero-shot: the mean
patch feature of the frame nearest the text of `bench.dense_quality`'s scene prompt for "urban" among
the scene prompts (no scenario label is read); the share of frames so edited is printed.
An experiment, not part of the package.
"""

from __future__ import annotations

import argparse
import json

import torch
from torch.nn.functional import normalize

from bench.dense_quality import ATTRIBUTE_PROMPTS
from bench.paper_cross_modal import CALIBRATION_SEED
from da_engine.latent import ConceptBank, match, similarity
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.select import drive_on_selection_seeds
from da_engine.runtime import configure_cpu, tune_allocator
from da_engine.world.frames import sample_frames
from da_engine.world.labels import SCENE_CONCEPTS
from da_engine.world.scenario import ID_SCENARIO

SCENE_PROMPTS = ATTRIBUTE_PROMPTS["scene"]


class ReplaceByConcept:
    """Every patch becomes ``substitutes[..., i]``, i its best text match in ``bank`` (a latent
    transform); substitutes (K, D) for every position, or (H', W', K, D) one set per grid position."""

    def __init__(
        self,
        bank: ConceptBank,
        substitutes: torch.Tensor,
        concepts: torch.Tensor,
        margin: float | None,
        keep_flagged: tuple[DrivingPolicy, float] | None,
        rows: torch.Tensor,
        shift: str | None = None,
    ) -> None:
        self.bank, self.substitutes, self.concepts, self.rows = bank, substitutes, concepts, rows
        self.margin, self.keep_flagged, self.shift = margin, keep_flagged, shift

    def __call__(self, features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        # The best and second-best concept of every patch, from one product with the bank.
        (best, second), (index, _) = (t.unbind(-1) for t in similarity(features, self.bank).topk(2, dim=-1))
        table = self.substitutes
        if table.dim() == 2:
            replaced = table[index]
        else:
            rows, cols = torch.meshgrid(
                torch.arange(table.shape[0]), torch.arange(table.shape[1]), indexing="ij"
            )
            replaced = table[rows, cols, index]
        chosen = self.concepts[index] & self.rows[:, None]
        if self.margin is not None:
            chosen &= best - second > self.margin
        if self.keep_flagged is not None:
            policy, threshold = self.keep_flagged
            with torch.no_grad():
                chosen &= torch.sigmoid(policy.first_pass_obstacle_logits(features)) <= threshold
        if self.shift is not None:
            replaced = self.shifted(features, replaced, chosen)
        return torch.where(chosen[..., None], replaced, features)

    def shifted(self, features: torch.Tensor, replaced: torch.Tensor, chosen: torch.Tensor) -> torch.Tensor:
        """The chosen patches moved by one offset each (of the frame, or of each grid row): the mean of
        substitute minus feature over them, so the frame's drift goes and what tells patches apart stays."""
        weight = chosen[..., None].to(features.dtype)
        dims = (-3, -2) if self.shift == "frame" else (-2,)
        offset = ((replaced - features) * weight).sum(dims, keepdim=True)
        offset = offset / weight.sum(dims, keepdim=True).clamp_min(1)
        return normalize(features + offset, dim=-1)


class OnlyInScene:
    """``transform`` applied only to the frames whose mean patch feature is nearest ``prompts[scene]``
    among ``prompts`` (S, D): the model's own zero-shot call of the scene, frame by frame."""

    def __init__(self, transform: ReplaceByConcept, prompts: torch.Tensor, scene: int) -> None:
        self.transform, self.prompts, self.scene = transform, prompts, scene
        self.frames = self.edited = 0

    def __call__(self, features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        mean = normalize(features.flatten(1, -2).mean(1), dim=-1)
        hit = (mean @ self.prompts.T).argmax(-1) == self.scene
        self.frames, self.edited = self.frames + len(hit), self.edited + int(hit.sum())
        return torch.where(hit[:, None, None, None], self.transform(features, generator), features)


class FlagsFromRawFeatures(torch.nn.Module):
    """The policy with its first pass (obstacle flags: the gate's exception, the obstacle channel) on the
    raw features and its driving pass on ``transform``'s: obstacles read as the model sees them, the
    rest of the street as canonicalised."""

    def __init__(self, policy: DrivingPolicy, transform: ReplaceByConcept, unflag: torch.Tensor) -> None:
        super().__init__()
        self.policy, self.transform, self.unflag = policy, transform, unflag

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        policy = self.policy
        probability = torch.sigmoid(policy.first_pass_obstacle_logits(grid))
        unflagged = self.unflag[match(grid, self.transform.bank).index]
        probability = probability.masked_fill(unflagged, 0).flatten(1)
        tokens = policy.forward_features(self.transform(grid), probability)
        return policy.forward_head(tokens) * policy.action_std + policy.action_mean


def substitutes(
    bank: ConceptBank, calibration: torch.Tensor, replace_with: str, fallback: torch.Tensor | None = None
) -> torch.Tensor:
    """(K, D) vectors for the bank's concepts, from (N, D) calibration patch features; a centroid of a
    concept no calibration patch matches is taken from ``fallback`` (default: the ``gap`` vector)."""
    text = bank.embeddings
    shifted = normalize(text + calibration.mean(0) - text.mean(0), dim=-1)
    if replace_with == "text":
        return text
    if replace_with == "gap":
        return shifted
    best = match(calibration, bank).index
    out = (shifted if fallback is None else fallback).clone()
    for concept in best.unique():
        out[concept] = normalize(calibration[best == concept].mean(0), dim=0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replace-with", choices=("text", "centroid", "gap"), default="centroid")
    parser.add_argument("--per-position", action="store_true")
    parser.add_argument("--concepts", nargs="+", default=None, help="replace only these (default: all)")
    parser.add_argument("--margin", type=float, default=None)
    parser.add_argument("--keep-flagged", type=float, default=None)
    parser.add_argument("--rows", type=int, nargs="+", default=None, help="token rows to edit (default: all)")
    parser.add_argument("--shift", choices=("frame", "row"), default=None)
    parser.add_argument("--flags-from-raw", action="store_true")
    parser.add_argument("--unflag", nargs="+", default=[], help="with --flags-from-raw: never flag these")
    parser.add_argument("--only-scene", choices=tuple(SCENE_PROMPTS), default=None)
    parser.add_argument("--scenario", default="ID")
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.only_scene is not None and args.flags_from_raw:
        raise ValueError("--only-scene and --flags-from-raw do not combine")
    configure_cpu(args.threads)
    tune_allocator()
    loaded = load_policy("ours")
    featurizer = loaded.featurizer(load_model(loaded.manifest["featurizer"]["model_id"]))
    bank = ConceptBank.from_model(featurizer.model, list(SCENE_CONCEPTS))
    height, width = loaded.frame_size
    frames = sample_frames([ID_SCENARIO], n=args.frames, seed=CALIBRATION_SEED, height=height, width=width)
    with torch.inference_mode():
        grids = featurizer(frames.rgb)
    calibration = grids.flatten(0, -2)
    table = substitutes(bank, calibration, args.replace_with)
    if args.per_position:
        table = torch.stack(
            [
                torch.stack(
                    [
                        substitutes(bank, grids[:, i, j], args.replace_with, table)
                        for j in range(grids.shape[2])
                    ]
                )
                for i in range(grids.shape[1])
            ]
        )
    concepts = torch.tensor([args.concepts is None or text in args.concepts for text in bank.texts])
    flagged = None if args.keep_flagged is None else (loaded.policy, args.keep_flagged)
    rows = torch.tensor([args.rows is None or row in args.rows for row in range(grids.shape[1])])
    transform = ReplaceByConcept(bank, table, concepts, args.margin, flagged, rows, args.shift)
    if args.only_scene is not None:
        prompts = featurizer.model.encode_text(list(SCENE_PROMPTS.values()), templates=["{}"])
        transform = OnlyInScene(transform, prompts, list(SCENE_PROMPTS).index(args.only_scene))
    if args.flags_from_raw:
        unflag = torch.tensor([text in args.unflag for text in bank.texts])
        driver, transform = FlagsFromRawFeatures(loaded.policy, transform, unflag), None
    else:
        driver = loaded.policy
    result = drive_on_selection_seeds(
        driver, featurizer, args.scenario, args.trials, loaded.frame_size, latent_transform=transform
    )
    (run,) = result.scenarios
    cosine = torch.nn.functional.cosine_similarity(calibration.mean(0), bank.embeddings.mean(0), dim=0)
    print(
        json.dumps(
            {
                "replace_with": args.replace_with,
                "per_position": args.per_position,
                "concepts": args.concepts,
                "margin": args.margin,
                "keep_flagged": args.keep_flagged,
                "frames": args.frames,
                "rows": args.rows,
                "shift": args.shift,
                "only_scene": args.only_scene,
                "edited_frame_share": (
                    round(transform.edited / max(transform.frames, 1), 4)
                    if isinstance(transform, OnlyInScene)
                    else None
                ),
                "flags_from_raw": args.flags_from_raw,
                "unflag": args.unflag,
                "scenario": run.scenario,
                "trials": args.trials,
                "soft_success": round(run.mean, 4),
                "failures_by_maneuver": run.failures_by_maneuver,
                "failures_by_reason": run.failures_by_reason,
                "cosine_image_mean_text_mean": round(float(cosine), 4),
            }
        )
    )


if __name__ == "__main__":
    main()
