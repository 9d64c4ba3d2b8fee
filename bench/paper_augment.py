"""Paper Table IV: data augmentation with language, per-scenario OOD deltas vs no augmentation.

    python -m bench.paper_augment [--trials 100] [--policy ours=DIR] [--augmented DIR] \
        [--train-args "--method ours ..."] [--finetune-epochs 1] [--keep-obstacles] [--quick]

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

``--keep-obstacles`` trains the augmented policy with ``--augment-keep-obstacles``: no token an
obstacle touches is swapped. Target: mean OOD gain >= +3 % (paper +5.47 %) with ID not below 0.98.
"""

from __future__ import annotations

import json
import shlex
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.paper_common import (
    PAPER_AUGMENT,
    RUNS_DIR,
    SCENE_CONCEPTS,
    Checkpoint,
    Resources,
    fmt,
    markdown_table,
    ood_rows,
    ood_summary,
    paper_parser,
    parse,
    summary_of,
    write_report,
)
from da_engine.latent import ConceptBank, SwapTransform
from da_engine.policy.checkpoint import MANIFEST, load_policy
from da_engine.policy.train import main as train_main
from da_engine.world.scenario import PAPER_SCENARIOS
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


def _without(argv: list[str], flags: Sequence[str]) -> list[str]:
    """``argv`` with each ``--flag VALUE`` pair of ``flags`` removed."""
    out, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item in flags:
            skip = True
        else:
            out.append(item)
    return out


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
    argv = [*_without(args_list, ("--out", "--augment")), "--out", str(out)]
    argv = [item for item in argv if item != "--augment-keep-obstacles"]  # the augmented run's alone
    if augment is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "augment.json").write_text(json.dumps(augment.to_config()))
        argv += ["--augment", str(out / "augment.json")]
        if keep_obstacles:
            argv.append("--augment-keep-obstacles")
    print("training:", shlex.join(argv), flush=True)
    train_main(argv)
    return out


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
    parser.add_argument("--work-dir", default=str(RUNS_DIR / "augment"), help="where retrained policies go")
    args = parse(parser, argv)
    if args.finetune_epochs < 1:
        raise ValueError(f"--finetune-epochs must be >= 1, got {args.finetune_epochs}")
    started = time.perf_counter()
    work = Path(args.work_dir)
    name = "augmented-keep-obstacles" if args.keep_obstacles else "augmented"
    recipe, base_args = "retrain", []
    if args.train_args is not None:
        base_args = shlex.split(args.train_args)
        args.policy["ours"] = str(train(base_args, work / "baseline", None))
    elif args.augmented is not None:
        recipe = "given (--augmented)"
    else:
        given = args.policy.get("ours", "ours")
        manifest = load_policy(given).manifest
        command = shlex.split(manifest["command"])
        base_args = command[3:]
        if command[:3] != TRAIN_COMMAND:
            recipe = f"fine-tune of {given} (sha256 {manifest['sha256'][:8]})"
            base_args = finetune_args(given, manifest, args.finetune_epochs)
            # Same dir, same twins: named by the baseline's weights and the epochs.
            work = work / f"finetune-{manifest['sha256'][:8]}-e{args.finetune_epochs}"
            args.policy["ours"] = str(train(base_args, work / "control", None))
    resources = Resources(args)
    baseline, _ = resources.policy("ours")
    transform = augment_transform(resources.policy("ours")[1].model, args.swap_prob)
    if args.augmented is None:
        args.augmented = str(train(base_args, work / name, transform, args.keep_obstacles))
    args.policy["augmented"] = args.augmented
    augmented_manifest = load_policy(args.augmented).manifest
    if augmented_manifest.get("frame_size") != list(baseline.frame_size):
        raise ValueError("--augmented must use the baseline's frame size")
    # What the augmented policy was trained with, read from its manifest (also for --augmented).
    keeps_obstacles = bool(augmented_manifest.get("train_config", {}).get("augment_keeps_obstacles", False))
    checkpoint = Checkpoint(NAME, args)
    rows = ood_rows(args.quick)
    scores = {
        method: {
            row: checkpoint.get(
                f"{method}/{row}",
                lambda m=method, r=row: summary_of(resources.evaluate(m, [PAPER_SCENARIOS[r]])),
            )["soft_success"]
            for row in rows
        }
        for method in ("ours", "augmented")
    }
    delta = {row: scores["augmented"][row] - scores["ours"][row] for row in rows}
    ood = [row for row in rows if row != "ID"]
    gain = sum(delta[r] for r in ood) / len(ood)
    augmented_id = scores["augmented"]["ID"]
    table = [
        [
            row,
            scores["ours"][row],
            scores["augmented"][row],
            f"{100 * delta[row]:+.2f} %",
            percent(PAPER_AUGMENT.get(row)),
        ]
        for row in rows
    ]
    table.append(["**mean OOD**", None, None, f"{100 * gain:+.2f} %", percent(PAPER_AUGMENT["All"])])
    met = gain >= 0.03 and augmented_id >= 0.98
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
            "",
            markdown_table(["row", "no augmentation", "augmented", "delta", "paper delta"], table),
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
