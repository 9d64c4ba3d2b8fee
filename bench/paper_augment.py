"""Paper Table IV: data augmentation with language, per-scenario OOD deltas vs no augmentation.

    python -m bench.paper_augment [--trials 100] [--policy ours=DIR] [--augmented DIR] \
        [--train-args "--method ours ..."] [--finetune-epochs 1] [--seeds 0 1 2] [--keep-obstacles] [--quick]

Augmentation: patches whose best match among `SCENE_CONCEPTS` is "tree" or "dark" are swapped (prob
``--swap-prob``) for the text feature of a random non-drivable object from the rule-based stub's
knowledge (`prompts/concepts.json`, "non_drivable": what the paper asks an LLM for). The augmented
policy is trained with `python -m da_engine.policy.train` on the same data, seeds and settings as the
policy it is compared with, in one of two ways:

- retrain: the baseline manifest's own training command plus ``--augment``, or, with ``--train-args``,
  both the baseline and the augmented policy trained from those arguments;
- fine-tune, when the baseline was not made by one training command (the shipped ``ours``: a chain of
  fine-tunes, a gate and drift removal put in front, whose first weights are only in git history): two
  twins continue the baseline's own weights with ``--self-distill`` for ``--finetune-epochs`` epochs on
  the data of its training chain, one with ``--augment`` and one without (the control). The control is
  the "no augmentation" column, so the delta is the augmentation's alone.

Where both policies are trained here (a fine-tune, or ``--train-args``), ``--seeds`` trains one pair per
training seed (`da_engine.policy.train --seed`) and the table averages the pairs: one epoch of
fine-tuning alone moves the mean OOD score by up to 0.07 between seeds (session 23).

``--keep-obstacles`` trains the augmented policy with ``--augment-keep-obstacles``: no token an
obstacle touches is swapped. Target: mean OOD gain >= +3 % (paper +5.47 %) with ID not below 0.98.
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.paper_common import (
    PAPER_AUGMENT,
    RUNS_DIR,
    Checkpoint,
    Resources,
    fmt,
    markdown_table,
    ood_rows,
    paper_parser,
    parse,
    summary_of,
    write_report,
)
from da_engine.latent import ConceptBank, SwapTransform
from da_engine.policy.checkpoint import MANIFEST, load_policy
from da_engine.policy.train import main as train_main
from da_engine.world.labels import SCENE_CONCEPTS
from da_engine.world.scenario import PAPER_SCENARIOS, ood_summary
from prompts import KNOWLEDGE_PATH

NAME = "paper_augment"
SOURCES = ("tree", "dark")
TRAIN_COMMAND = ["python", "-m", "da_engine.policy.train"]
# The options of a training command that say what data it recorded and how it featurized it; a fine-tune
# repeats them (``--init`` refuses another featurizer), and keeps the obstacle loss and maneuver weights.
DATA_OPTIONS = frozenset(
    {
        "--method",
        "--model",
        "--layer",
        "--stride",
        "--fovea",
        "--fovea-zoom",
        "--scenario",
        "--train-episodes",
        "--val-episodes",
        "--horizon",
        "--data-seed",
        "--late-reaction-prob",
        "--catch-up-freq",
        "--reactive-range",
        "--obstacle-loss",
        "--maneuver-weights",
        "--batch-size",
    }
)
FINETUNE_LR = 3e-4  # the learning rate of every fine-tune in the shipped policy's chain


def non_drivable_targets() -> list[str]:
    """Every non-drivable object the stub knows, scene-independent and per scene, deduplicated."""
    entry = json.loads(KNOWLEDGE_PATH.read_text())["targets"]["non_drivable"]
    return list(dict.fromkeys([*entry["always"], *(t for group in entry["scene"].values() for t in group)]))


def augment_transform(model: Any, prob: float) -> SwapTransform:
    source = ConceptBank.from_model(model, SCENE_CONCEPTS)
    target = ConceptBank.from_model(model, non_drivable_targets())
    return SwapTransform(
        source, target, dict.fromkeys(SOURCES, list(target.texts)), threshold=None, prob=prob
    )


def percent(value: float | None) -> str | None:
    return None if value is None else f"{100 * value:+.2f} %"


def option_groups(argv: Sequence[str]) -> list[list[str]]:
    """``["--a", "1", "2", "--b"]`` -> ``[["--a", "1", "2"], ["--b"]]``: each option with its values."""
    groups: list[list[str]] = []
    for item in argv:
        if item.startswith("--") or not groups:
            groups.append([item])
        else:
            groups[-1].append(item)
    return groups


def first_training_command(manifest: dict[str, Any]) -> list[str] | None:
    """The arguments of the first `da_engine.policy.train` command in a manifest's chain (its own command,
    then what it was built from: ``source``, ``init``), or None."""
    command = shlex.split(manifest.get("command") or "")
    if command[:3] == TRAIN_COMMAND:
        return command[3:]
    for key in ("source", "init"):
        if isinstance(manifest.get(key), dict):
            found = first_training_command(manifest[key])
            if found is not None:
                return found
    return None


def finetune_args(baseline: str, manifest: dict[str, Any], epochs: int) -> list[str]:
    """Training arguments that continue ``baseline`` by self-distillation on its chain's own data."""
    found = first_training_command(manifest)
    if found is None:
        raise ValueError(
            f"no da_engine.policy.train command in the manifest chain of {baseline}: pass --train-args "
            "or --augmented"
        )
    data = [item for group in option_groups(found) if group[0] in DATA_OPTIONS for item in group]
    return [*data, "--init", baseline, "--self-distill", "--epochs", str(epochs), "--lr", str(FINETUNE_LR)]


def train(
    args_list: list[str], out: Path, augment: SwapTransform | None, keep_obstacles: bool = False
) -> Path:
    if (out / MANIFEST).exists():  # a finished training of an earlier run (same settings: same dir)
        return out
    # --out and the augmentation options are this run's own, not the recipe's.
    own = ("--out", "--augment", "--augment-keep-obstacles")
    argv = [item for group in option_groups(args_list) if group[0] not in own for item in group]
    argv += ["--out", str(out)]
    if augment is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "augment.json").write_text(json.dumps(augment.to_config()))
        argv += ["--augment", str(out / "augment.json")]
        if keep_obstacles:
            argv.append("--augment-keep-obstacles")
    print("training:", shlex.join(argv), flush=True)
    train_main(argv)
    return out


def seed_suffix(seed: int) -> str:
    """What names a training seed's twins and resume file (seed 0: none, the single-seed names)."""
    return "" if seed == 0 else f"-seed{seed}"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = paper_parser(NAME, __doc__)
    parser.add_argument("--augmented", default=None, help="an already trained augmented checkpoint")
    parser.add_argument("--train-args", default=None, help="train both policies from these CLI arguments")
    parser.add_argument("--swap-prob", type=float, default=0.5, help="chance a tree/dark patch is swapped")
    parser.add_argument(
        "--keep-obstacles", action="store_true", help="never swap a token an obstacle touches (training)"
    )
    parser.add_argument(
        "--finetune-epochs",
        type=int,
        default=1,
        help="self-distillation epochs of both twins when the baseline is fine-tuned, not retrained",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0],
        help="training seeds (`--seed` of da_engine.policy.train): where both policies are trained (a "
        "fine-tune, or --train-args) each seed trains its own pair, and the table averages the pairs",
    )
    parser.add_argument("--work-dir", default=str(RUNS_DIR / "augment"), help="where retrained policies go")
    args = parse(parser, argv)
    if args.finetune_epochs < 1:
        raise ValueError(f"--finetune-epochs must be >= 1, got {args.finetune_epochs}")
    if len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
        raise ValueError(f"--seeds must be distinct seeds >= 0, got {args.seeds}")
    started = time.perf_counter()
    work = Path(args.work_dir)
    name = "augmented-keep-obstacles" if args.keep_obstacles else "augmented"
    overrides = dict(args.policy)  # the user's --policy entries; each pair's resume file sees these
    # What trains the arm without augmentation: "baseline" (--train-args), "control" (a fine-tune), or
    # nothing (the given baseline is compared as it is).
    recipe, base_args, control_name = "retrain", [], None
    if args.train_args is not None:
        base_args, control_name = shlex.split(args.train_args), "baseline"
    elif args.augmented is not None:
        recipe = "given (--augmented)"
    else:
        given = overrides.get("ours", "ours")
        manifest = load_policy(given).manifest
        command = shlex.split(manifest["command"])
        base_args = command[3:]
        if command[:3] != TRAIN_COMMAND:
            recipe = f"fine-tune of {given} (sha256 {manifest['sha256'][:8]})"
            base_args = finetune_args(given, manifest, args.finetune_epochs)
            # Same dir, same twins: named by the baseline's weights and the epochs.
            work = work / f"finetune-{manifest['sha256'][:8]}-e{args.finetune_epochs}"
            control_name = "control"
    if len(args.seeds) > 1 and control_name is None:
        raise ValueError(
            "--seeds: more than one seed needs both policies trained here (a fine-tune of a baseline no "
            "single training command made, or --train-args), not a given baseline"
        )

    def seeded(seed: int) -> list[str]:
        return base_args if seed == 0 else [*base_args, "--seed", str(seed)]

    pairs: dict[int, dict[str, str]] = {}  # training seed -> {"ours": checkpoint, "augmented": checkpoint}
    for seed in args.seeds:
        control = overrides.get("ours", "ours")
        if control_name is not None:
            control = str(train(seeded(seed), work / f"{control_name}{seed_suffix(seed)}", None))
        pairs[seed] = {"ours": control}
        args.policy[f"ours{seed_suffix(seed)}"] = control
    resources = Resources(args)
    first = f"ours{seed_suffix(args.seeds[0])}"
    frame_size = list(resources.policy(first)[0].frame_size)
    transform = augment_transform(resources.policy(first)[1].model, args.swap_prob)
    for seed in args.seeds:
        augmented = args.augmented or str(
            train(seeded(seed), work / f"{name}{seed_suffix(seed)}", transform, args.keep_obstacles)
        )
        pairs[seed]["augmented"] = args.policy[f"augmented{seed_suffix(seed)}"] = augmented
    manifests = [load_policy(pair["augmented"]).manifest for pair in pairs.values()]
    if any(m.get("frame_size") != frame_size for m in manifests):
        raise ValueError("--augmented must use the baseline's frame size")
    # What the augmented policy was trained with, read from its manifest (also for --augmented).
    keeps_obstacles = all(m.get("train_config", {}).get("augment_keeps_obstacles", False) for m in manifests)
    rows = ood_rows(args.quick)
    by_seed: dict[int, dict[str, dict[str, float]]] = {}
    for seed, pair in pairs.items():
        # One resume file per pair, with that pair as its policies: a single-seed run's cells carry over.
        resume = None if args.checkpoint is None else Path(args.checkpoint)
        if resume is not None and seed != 0:
            resume = resume.with_name(f"{resume.stem}{seed_suffix(seed)}{resume.suffix}")
        checkpoint = Checkpoint(
            f"{NAME}{seed_suffix(seed)}",
            argparse.Namespace(**{**vars(args), "policy": {**overrides, **pair}, "checkpoint": resume}),
        )
        by_seed[seed] = {arm: {} for arm in ("ours", "augmented")}
        for arm, cells in by_seed[seed].items():
            method = f"{arm}{seed_suffix(seed)}"
            for row in rows:
                cell = checkpoint.get(
                    f"{arm}/{row}",
                    lambda m=method, r=row: summary_of(resources.evaluate(m, [PAPER_SCENARIOS[r]])),
                )
                cells[row] = cell["soft_success"]
    scores = {
        arm: {row: sum(s[arm][row] for s in by_seed.values()) / len(by_seed) for row in rows}
        for arm in ("ours", "augmented")
    }
    ood = [row for row in rows if row != "ID"]

    def mean_gain(arms: dict[str, dict[str, float]]) -> float:
        return sum(arms["augmented"][r] - arms["ours"][r] for r in ood) / len(ood)

    delta = {row: scores["augmented"][row] - scores["ours"][row] for row in rows}
    gain, gain_by_seed = mean_gain(scores), {seed: mean_gain(s) for seed, s in by_seed.items()}
    augmented_id = scores["augmented"]["ID"]
    several = len(by_seed) > 1
    table = [
        [
            row,
            scores["ours"][row],
            scores["augmented"][row],
            f"{100 * delta[row]:+.2f} %",
            *(
                [" / ".join(f"{100 * (s['augmented'][row] - s['ours'][row]):+.1f}" for s in by_seed.values())]
                if several
                else []
            ),
            percent(PAPER_AUGMENT.get(row)),
        ]
        for row in rows
    ]
    seeds_cell = [" / ".join(f"{100 * g:+.1f}" for g in gain_by_seed.values())] if several else []
    table.append(
        ["**mean OOD**", None, None, f"{100 * gain:+.2f} %", *seeds_cell, percent(PAPER_AUGMENT["All"])]
    )
    met = gain >= 0.03 and augmented_id >= 0.98
    headers = ["row", "no augmentation", "augmented", "delta"]
    headers += [f"delta by seed ({', '.join(map(str, by_seed))}), %"] if several else []
    body = "\n".join(
        [
            f"Swap: patches best matching {', '.join(SOURCES)} (among {len(SCENE_CONCEPTS)} scene "
            "concepts) -> "
            f"random of {len(transform.target_bank)} non-drivable objects, prob {args.swap_prob}"
            + ("; tokens an obstacle touches are never swapped." if keeps_obstacles else "."),
            ""
            if not recipe.startswith("fine-tune")
            else f"Recipe: {recipe}; both policies continue its weights by self-distillation for "
            f"{args.finetune_epochs} epoch(s) on its training data, the augmented one with the swap; 'no "
            "augmentation' is the control twin.",
            f"Training seeds {', '.join(map(str, by_seed))}: one pair of policies each; the scores are "
            "their means."
            if several
            else "",
            "",
            markdown_table([*headers, "paper delta"], table),
            "",
            f"Target (mean OOD gain >= +3 %, augmented ID >= 0.98): {'met' if met else '**MISSED**'} "
            f"(gain {100 * gain:+.2f} %, ID {fmt(augmented_id)}).",
        ]
    )

    def plot(path: Path) -> None:
        import matplotlib.pyplot as plt

        figure, ax = plt.subplots(figsize=(9, 3))
        ax.bar(rows, [100 * delta[r] for r in rows])
        ax.axhline(0, color="black", linewidth=0.6)
        ax.set_ylabel("soft success delta (%)")
        ax.tick_params(axis="x", rotation=45, labelsize=8)
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)

    payload = {
        "rows": rows,
        "soft_success": scores,
        "delta": delta,
        "mean_ood_gain": gain,
        "training_seeds": list(by_seed),
        "by_seed": {
            str(seed): {"soft_success": s, "mean_ood_gain": gain_by_seed[seed]} for seed, s in by_seed.items()
        },
        "summary": {m: ood_summary(scores[m]) for m in scores},
        "target": {"gain": 0.03, "id": 0.98, "met": met},
        "augment": transform.to_config(include_embeddings=False),
        "augment_keeps_obstacles": keeps_obstacles,
        "recipe": recipe,
        "paper": PAPER_AUGMENT,
        "policies": resources.provenance(),
    }
    write_report(NAME, args, "Paper Table IV — data augmentation with language", body, payload, started, plot)
    return payload


if __name__ == "__main__":
    main()
