"""Driving policies: featurizers, the shared transformer head, feature caches, training, checkpoints.

Methods (the paper's comparison): ``ours`` (masked-attention patch features), ``ivit`` (intermediate ViT
tokens), ``mf`` (segment masks + crop embeddings), ``no_fm`` (a CNN on pixels from scratch). All share
`DrivingPolicy`'s transformer head and `train_policy`'s loop; `build_featurizer(method, model)` gives
what feeds each one.
"""

from da_engine.policy.checkpoint import LoadedPolicy, load_policy, save_checkpoint
from da_engine.policy.data import FeatureSet, RolloutSet, featurize_rollouts
from da_engine.policy.featurizers import (
    METHODS,
    Featurizer,
    FMFeaturizer,
    LatentTransform,
    MFFeaturizer,
    PixelFeaturizer,
    build_featurizer,
    featurizer_from_config,
)
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.policy.trainer import TrainConfig, TrainResult, policy_config_for, train_policy

__all__ = [
    "METHODS",
    "DrivingPolicy",
    "FMFeaturizer",
    "FeatureSet",
    "Featurizer",
    "LatentTransform",
    "LoadedPolicy",
    "MFFeaturizer",
    "PixelFeaturizer",
    "PolicyConfig",
    "RolloutSet",
    "TrainConfig",
    "TrainResult",
    "build_featurizer",
    "featurize_rollouts",
    "featurizer_from_config",
    "load_policy",
    "policy_config_for",
    "save_checkpoint",
    "train_policy",
]
