"""Seed ranges: training, model selection and evaluation never see the same episode.

A world episode is fully determined by its reset seed (road, actors, start perturbation), so keeping
the three uses apart is a matter of keeping their seed ranges apart:

* training episodes:          [1_000_000, 2_000_000)  -- `train_seeds(data_seed, n)`
* validation / early stopping: [2_000_000, 3_000_000)  -- `validation_seeds(data_seed, n)`
* evaluation: any seed outside [1_000_000, 3_000_000); `closed_loop` refuses reserved ones and
  defaults to trials 0..trials-1.
* closed-loop model selection:  [2_900_000, 3_000_000)  -- `SELECTION_SEEDS`: driving episodes for
  choosing between trained policies (`da_engine.policy.select`), inside the validation range so the
  choice never looks at an evaluation seed. (Data seeds 90..99 would put validation blocks here too;
  the ones in use are far below.)

Each data seed owns a block of `BLOCK` consecutive episode seeds inside the training and validation
ranges, so datasets built from different data seeds are disjoint too.
"""

from __future__ import annotations

TRAIN_SEEDS = range(1_000_000, 2_000_000)
VALIDATION_SEEDS = range(2_000_000, 3_000_000)
RESERVED_SEEDS = range(TRAIN_SEEDS.start, VALIDATION_SEEDS.stop)
SELECTION_SEEDS = range(2_900_000, 3_000_000)
BLOCK = 10_000  # episodes per data seed
MAX_DATA_SEED = len(TRAIN_SEEDS) // BLOCK - 1


def _block(base: range, data_seed: int, episodes: int) -> range:
    if not 0 <= data_seed <= MAX_DATA_SEED:
        raise ValueError(f"data_seed must be in [0, {MAX_DATA_SEED}], got {data_seed}")
    if not 0 <= episodes <= BLOCK:
        raise ValueError(f"episodes must be in [0, {BLOCK}], got {episodes}")
    start = base.start + data_seed * BLOCK
    return range(start, start + episodes)


def train_seeds(data_seed: int, episodes: int) -> range:
    """Reset seeds of the training episodes of one dataset."""
    return _block(TRAIN_SEEDS, data_seed, episodes)


def validation_seeds(data_seed: int, episodes: int) -> range:
    """Reset seeds of the validation (model-selection) episodes of one dataset."""
    return _block(VALIDATION_SEEDS, data_seed, episodes)


def check_evaluation_seeds(seed: int, count: int) -> None:
    """Evaluation trials use seeds seed..seed+count-1; none may be a training or validation seed."""
    if seed < 0 or count < 1:
        raise ValueError(f"seed must be >= 0 and trials >= 1, got seed={seed}, trials={count}")
    if seed < RESERVED_SEEDS.stop and seed + count > RESERVED_SEEDS.start:
        raise ValueError(
            f"evaluation seeds {seed}..{seed + count - 1} overlap the training/validation range "
            f"[{RESERVED_SEEDS.start}, {RESERVED_SEEDS.stop}); pick seed + trials <= {RESERVED_SEEDS.start} "
            f"or seed >= {RESERVED_SEEDS.stop}"
        )


def check_selection_seeds(seed: int, count: int) -> None:
    """Model-selection trials use seeds seed..seed+count-1, all inside `SELECTION_SEEDS`."""
    if count < 1 or seed < SELECTION_SEEDS.start or seed + count > SELECTION_SEEDS.stop:
        raise ValueError(
            f"model-selection seeds {seed}..{seed + count - 1} must lie in [{SELECTION_SEEDS.start}, "
            f"{SELECTION_SEEDS.stop}) (trials >= 1)"
        )
