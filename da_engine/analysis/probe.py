"""Linear maneuver probe (the paper's "Linear Classifier" analysis).

Do the patch features of rollouts hold the driving maneuver in a linearly readable form?

1. K-means (``clusters`` centres, paper: 4) over the patch features of every rollout frame;
2. each patch becomes its vector of Euclidean distances to the centres, so a frame is an (H', W', K) map;
3. one LinearSVC per maneuver (lane_stable / avoidance / recovery, one-vs-rest) on the flattened maps,
   trained on the frames of ``train_trajectories`` episodes and tested on the frames of the other
   (disjoint) episodes (paper: 10 and 90);
4. each centre is anchored to its best-matching concepts (cosine between the normalised centre and the
   concept text features), and the SVC coefficients reshaped to (H', W', K) are the heat maps
   (`plot_coefficients`): where in the image closeness to a concept pushes towards a maneuver.

`fit_probe` runs 1-4 on precomputed features; `run_probe` records expert rollouts of a scenario first
(episode seeds from the evaluation range, never a training or validation seed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from da_engine.latent import ConceptBank

if TYPE_CHECKING:
    from da_engine.models.base import VisionLanguageModel

DEFAULT_CONCEPTS = ("car", "road", "tree", "sky", "dark")  # the lineage's matching pool
MANEUVERS = ("lane_stable", "avoidance", "recovery")


@dataclass(frozen=True)
class ProbeConfig:
    clusters: int = 4
    train_trajectories: int = 10
    test_trajectories: int = 90
    horizon_s: float = 20.0
    frame_size: tuple[int, int] = (96, 160)
    frame_stride: int = 2  # record every n-th control step of a rollout
    kmeans_patches: int = 20_000  # patches sampled to fit K-means (all of them when fewer)
    svc_c: float = 0.1  # LinearSVC regularisation (on standardised distances)
    top_concepts: int = 3  # concepts listed per centre
    first_seed: int = 0  # episode seeds first_seed .. first_seed + train + test - 1 (evaluation range)

    def __post_init__(self) -> None:
        if self.clusters < 2:
            raise ValueError(f"clusters must be >= 2, got {self.clusters}")
        if self.train_trajectories < 1 or self.test_trajectories < 1:
            raise ValueError(
                "train_trajectories and test_trajectories must be >= 1, got "
                f"{self.train_trajectories} and {self.test_trajectories}"
            )
        if self.kmeans_patches < self.clusters or self.top_concepts < 1 or self.svc_c <= 0:
            raise ValueError(
                "kmeans_patches must be >= clusters, top_concepts >= 1 and svc_c > 0, got "
                f"{self.kmeans_patches}, {self.top_concepts}, {self.svc_c}"
            )


@dataclass(frozen=True)
class ManeuverScore:
    """Test-split numbers of one maneuver's one-vs-rest classifier."""

    test_frames: int  # frames labelled with the maneuver in the test split
    accuracy: float
    balanced_accuracy: float
    train_accuracy: float


@dataclass
class ProbeReport:
    centres: np.ndarray  # (K, D)
    cluster_concepts: list[list[str]]  # per centre, best-matching concepts, best first
    cluster_scores: list[list[float]]  # their cosine similarities
    coefficients: dict[str, np.ndarray]  # maneuver -> (H', W', K) SVC weights
    scores: dict[str, ManeuverScore]
    accuracy: float  # multi-class: argmax of the per-maneuver decision functions, test split
    train_episodes: list[int]
    test_episodes: list[int]
    train_frames: int
    test_frames: int
    scenario: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "clusters": len(self.centres),
            "cluster_concepts": self.cluster_concepts,
            "cluster_scores": self.cluster_scores,
            "accuracy": self.accuracy,
            "maneuvers": {m: asdict(s) for m, s in self.scores.items()},
            "coefficients": {m: c.tolist() for m, c in self.coefficients.items()},
            "train_episodes": self.train_episodes,
            "test_episodes": self.test_episodes,
            "train_frames": self.train_frames,
            "test_frames": self.test_frames,
        }


def fit_centres(
    features: torch.Tensor | np.ndarray, clusters: int, seed: int, max_patches: int
) -> np.ndarray:
    """K-means centres (K, D) of the patches of (N, H', W', D) features (a seeded sample of them)."""
    from sklearn.cluster import KMeans

    patches = np.asarray(features, dtype=np.float32).reshape(-1, np.shape(features)[-1])
    if len(patches) < clusters:
        raise ValueError(f"clusters must be <= the number of patches ({len(patches)}), got {clusters}")
    if len(patches) > max_patches:
        patches = patches[np.random.default_rng(seed).choice(len(patches), max_patches, replace=False)]
    return KMeans(n_clusters=clusters, n_init=4, random_state=seed).fit(patches).cluster_centers_


def centre_distances(features: torch.Tensor | np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(..., K) Euclidean distance of every patch of (..., D) features to every centre."""
    x = torch.as_tensor(np.asarray(features, dtype=np.float32))
    c = torch.as_tensor(np.asarray(centres, dtype=np.float32))
    if x.shape[-1] != c.shape[-1]:
        raise ValueError(f"features have D={x.shape[-1]} but centres have D={c.shape[-1]}")
    return torch.cdist(x.reshape(-1, x.shape[-1]), c).reshape(*x.shape[:-1], len(c)).numpy()


def anchor_centres(
    centres: np.ndarray, bank: ConceptBank, top: int
) -> tuple[list[list[str]], list[list[float]]]:
    """Per centre, the ``top`` concepts of ``bank`` with the highest cosine to it, best first."""
    c = torch.nn.functional.normalize(torch.as_tensor(np.asarray(centres, dtype=np.float32)), dim=-1)
    if c.shape[-1] != bank.dim:
        raise ValueError(f"centres have D={c.shape[-1]} but the concept bank has D={bank.dim}")
    cosine = c @ bank.embeddings.T
    best = cosine.topk(min(top, len(bank)), dim=-1)
    names = [[bank.texts[i] for i in row] for row in best.indices.tolist()]
    return names, [[round(v, 4) for v in row] for row in best.values.tolist()]


def split_episodes(episodes: np.ndarray, train: int, test: int) -> tuple[list[int], list[int]]:
    """The first ``train`` distinct episodes (in order of appearance) train, the next ``test`` test."""
    distinct = list(dict.fromkeys(int(e) for e in episodes))
    if len(distinct) < train + 1:
        raise ValueError(
            "train_trajectories must leave at least one test episode: "
            f"{len(distinct)} episodes, train={train}"
        )
    return distinct[:train], distinct[train : train + test]


def fit_probe(
    features: torch.Tensor | np.ndarray,
    maneuvers: Sequence[str] | np.ndarray,
    episodes: Sequence[int] | np.ndarray,
    bank: ConceptBank,
    config: ProbeConfig = ProbeConfig(),
    seed: int = 0,
) -> ProbeReport:
    """Steps 1-4 of the module docstring on (N, H', W', D) features with per-frame labels."""
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import LinearSVC

    features = np.asarray(features, dtype=np.float32)
    maneuvers, episodes = np.asarray(maneuvers).astype(str), np.asarray(episodes)
    if features.ndim != 4 or not len(features) == len(maneuvers) == len(episodes):
        raise ValueError(
            f"features must be (N, H', W', D) with one maneuver and episode per frame, got {features.shape}, "
            f"{len(maneuvers)} maneuvers, {len(episodes)} episodes"
        )
    train_eps, test_eps = split_episodes(episodes, config.train_trajectories, config.test_trajectories)
    train, test = np.isin(episodes, train_eps), np.isin(episodes, test_eps)
    # Centres from training frames only: the test episodes stay unseen by every fitted part.
    centres = fit_centres(features[train], config.clusters, seed, config.kmeans_patches)
    maps = centre_distances(features, centres)  # (N, H', W', K)
    flat = maps.reshape(len(maps), -1)
    scaler = StandardScaler().fit(flat[train])
    x = scaler.transform(flat)
    known = [m for m in MANEUVERS if (maneuvers[train] == m).any()]
    known += sorted(set(maneuvers[train]) - set(known))
    scores: dict[str, ManeuverScore] = {}
    coefficients: dict[str, np.ndarray] = {}
    decisions = []
    for maneuver in known:
        y = maneuvers == maneuver
        if y[train].all():
            raise ValueError(f"maneuvers: every training frame is {maneuver!r}; the probe needs two classes")
        svc = LinearSVC(C=config.svc_c, class_weight="balanced", random_state=seed, max_iter=5000)
        svc.fit(x[train], y[train])
        predicted = svc.predict(x)
        positives, negatives = y[test], ~y[test]
        recall = [float((predicted[test][part] == y[test][part]).mean()) for part in (positives, negatives)]
        present = [r for r, part in zip(recall, (positives, negatives), strict=True) if part.any()]
        scores[maneuver] = ManeuverScore(
            int(positives.sum()),
            float((predicted[test] == y[test]).mean()),
            float(np.mean(present)),
            float((predicted[train] == y[train]).mean()),
        )
        coefficients[maneuver] = svc.coef_.reshape(maps.shape[1:])
        decisions.append(svc.decision_function(x[test]))
    chosen = np.asarray(known)[np.argmax(np.stack(decisions), axis=0)]
    names, sims = anchor_centres(centres, bank, config.top_concepts)
    return ProbeReport(
        centres,
        names,
        sims,
        coefficients,
        scores,
        float((chosen == maneuvers[test]).mean()),
        train_eps,
        test_eps,
        int(train.sum()),
        int(test.sum()),
    )


def run_probe(
    model: VisionLanguageModel,
    scenario: Any,
    clusters: int = 4,
    concepts: Sequence[str] | None = None,
    seed: int = 0,
    should_stop: Callable[[], bool] | None = None,
    config: ProbeConfig | None = None,
) -> ProbeReport:
    """Record expert rollouts of ``scenario``, featurize them with ``model``'s masked patch features, probe.

    ``clusters`` overrides ``config.clusters``; ``concepts`` (default `DEFAULT_CONCEPTS`) anchor the
    centres. ``should_stop`` is polled between rollout batches and raises `EvaluationCancelled`.
    """
    from dataclasses import replace

    from da_engine.evaluate import EvaluationCancelled
    from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
    from da_engine.policy.data import RolloutSet
    from da_engine.policy.featurizers import FMFeaturizer
    from da_engine.policy.seeds import check_evaluation_seeds
    from da_engine.world.scenario import as_scenario

    config = replace(config or ProbeConfig(), clusters=clusters)
    episodes = config.train_trajectories + config.test_trajectories
    check_evaluation_seeds(config.first_seed, episodes)
    scenario = as_scenario(scenario)
    bank = ConceptBank.from_model(model, list(concepts or DEFAULT_CONCEPTS))
    collect = CollectConfig(
        horizon_s=config.horizon_s, frame_size=config.frame_size, frame_stride=config.frame_stride
    )
    featurizer = FMFeaturizer(model, "masked")
    seeds = list(range(config.first_seed, config.first_seed + episodes))
    parts, grids = [], []
    for start in range(0, episodes, collect.batch_envs):
        if should_stop is not None and should_stop():
            raise EvaluationCancelled(f"run_probe cancelled after {start}/{episodes} rollouts")
        rollouts = collect_expert_rollouts(scenario, seeds[start : start + collect.batch_envs], collect)
        parts.append(rollouts)
        grids.append(featurizer.featurize(rollouts.frames))
    data = RolloutSet.concatenate(parts)
    report = fit_probe(torch.cat(grids), data.maneuvers, data.episodes, bank, config, seed)
    report.scenario = scenario.code
    return report


def plot_coefficients(report: ProbeReport, path: str | Path) -> Path:
    """Heat maps of the SVC coefficients: one row per maneuver, one column per (anchored) centre."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maneuvers = list(report.coefficients)
    k = len(report.centres)
    figure, axes = plt.subplots(len(maneuvers), k, figsize=(2.6 * k, 1.9 * len(maneuvers)), squeeze=False)
    for row, maneuver in enumerate(maneuvers):
        weights = report.coefficients[maneuver]
        scale = float(np.abs(weights).max()) or 1.0  # symmetric colour scale: red pushes towards the maneuver
        for col in range(k):
            ax = axes[row, col]
            ax.imshow(weights[..., col], cmap="bwr", vmin=-scale, vmax=scale)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(" / ".join(report.cluster_concepts[col][:2]), fontsize=8)
            if col == 0:
                score = report.scores[maneuver].balanced_accuracy
                ax.set_ylabel(f"{maneuver}\nbal.acc {score:.2f}", fontsize=8)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
