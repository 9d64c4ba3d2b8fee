"""Command line: record in-distribution expert data, cache features, train, write a checkpoint.

    python -m da_engine.policy.train --method ours|no_fm|ivit|mf [--model mini] [--augment transform.json] \
        --out DIR

Data: ``--train-episodes`` / ``--val-episodes`` perturbed expert episodes of the ID scenario (rural
summer dry day, training car types) from the seed blocks of ``--data-seed`` (`da_engine.policy.seeds`).
They are recorded once under ``$DA_ENGINE_CACHE_DIR/rollouts`` (default ``~/.cache/da_engine``, or
``--rollouts``) and their features cached once under ``$DA_ENGINE_CACHE_DIR/features`` (or
``--cache-dir``), so epochs and reruns are cheap; both are keyed by content, so every run and method
shares them safely. ``--augment`` takes a latent transform's ``to_config()`` JSON (file or inline) and
edits a fraction (``--augment-prob``) of each batch; ``--augment-keep-obstacles`` never edits a token
an obstacle touches; ``--obstacle-swap P`` paints every obstacle token of that fraction of the samples
with roadside features of the training frames (`da_engine.policy.gate.features_matching`; other class
words with ``--obstacle-swap-with``), so the expert's swerve is learned for whatever stands in the lane.
``--obstacle-loss W`` records where obstacles are in each frame (from the renderer's label maps) and
adds the auxiliary per-token obstacle loss with weight W (`da_engine.policy.trainer`). ``--dagger-rounds``
then lets the policy drive fresh training episodes, labels them with the expert and continues training
on the aggregate (DAgger). The checkpoint directory holds only the weights and a manifest recording the
command, code version, data seeds, model id and metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from da_engine.latent import ConceptBank, transform_from_spec
from da_engine.models.base import VisionLanguageModel
from da_engine.policy.checkpoint import LoadedPolicy, load_policy, save_checkpoint
from da_engine.policy.collect import DataConfig, collect_dataset, collect_policy_rollouts
from da_engine.policy.data import FeatureSet, featurize_rollouts
from da_engine.policy.featurizers import METHODS, Featurizer, build_featurizer
from da_engine.policy.gate import (
    ROADSIDE_WORDS,
    add_background_gate,
    background_words,
    features_matching,
    source_entry,
)
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.policy.seeds import train_seeds
from da_engine.policy.trainer import (
    TrainConfig,
    TrainResult,
    obstacle_targets,
    policy_config_for,
    train_policy,
)
from da_engine.runtime import configure_cpu
from da_engine.version import git_commit
from da_engine.world.expert import MANEUVERS, ExpertConfig
from da_engine.world.labels import CLASS_WORDS


def work_dir() -> Path:
    """Shared by all runs: rollouts and feature caches are keyed by content, so reuse is always safe."""
    return Path(os.environ.get("DA_ENGINE_CACHE_DIR", Path.home() / ".cache" / "da_engine"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m da_engine.policy.train", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--method", required=True, choices=METHODS)
    parser.add_argument("--model", default="mini", help="vision-language model id (FM methods)")
    parser.add_argument("--layer", type=int, default=None, help="dense-feature layer (ivit: token layer)")
    parser.add_argument(
        "--stride", type=int, default=None, help="dense-feature stride (FM methods; default: the patch size)"
    )
    parser.add_argument(
        "--fovea",
        type=int,
        nargs=4,
        default=None,
        metavar=("TOP", "LEFT", "HEIGHT", "WIDTH"),
        help="add a zoomed view of this crop of the frame (FM methods; see FMFeaturizer)",
    )
    parser.add_argument("--fovea-zoom", type=int, default=2, help="upsampling factor of the --fovea crop")
    parser.add_argument("--augment", default=None, help="latent transform config (JSON file or inline JSON)")
    parser.add_argument("--augment-prob", type=float, default=TrainConfig.augment_prob)
    parser.add_argument(
        "--augment-keep-obstacles",
        action="store_true",
        help="never edit a token an obstacle touches (from the renderer's label maps; records them)",
    )
    parser.add_argument(
        "--obstacle-swap",
        type=float,
        default=TrainConfig.obstacle_swap_prob,
        metavar="P",
        help="on this fraction of training samples paint every obstacle token with roadside features of "
        "the training frames (or --obstacle-swap-with's), labels kept (FM methods; records label maps)",
    )
    parser.add_argument(
        "--obstacle-swap-cover",
        type=float,
        default=TrainConfig.obstacle_swap_cover,
        metavar="C",
        help="paint the tokens an obstacle covers >= this share of (1e-9: every token it touches)",
    )
    parser.add_argument(
        "--obstacle-swap-with",
        nargs="+",
        default=None,
        metavar="WORD",
        help="class words whose ID patch features --obstacle-swap paints with (default: roadside; "
        "'road' paints the obstacle away, so only the obstacle channel can tell it was there)",
    )
    parser.add_argument("--scenario", default=None, help="training scenario code (default: the ID scenario)")
    parser.add_argument("--train-episodes", type=int, default=DataConfig.train_episodes)
    parser.add_argument("--val-episodes", type=int, default=DataConfig.val_episodes)
    parser.add_argument("--horizon", type=float, default=DataConfig.horizon_s, help="episode length (s)")
    parser.add_argument("--data-seed", type=int, default=DataConfig.data_seed)
    parser.add_argument(
        "--start-lateral",
        type=float,
        default=DataConfig.start_lateral_m,
        help="recorded episodes start up to this far (m, at most 2) left or right of the lane centre",
    )
    parser.add_argument(
        "--late-reaction-prob",
        type=float,
        default=DataConfig.late_reaction_prob,
        help="chance the recording driver reacts late to an obstacle (see CollectConfig)",
    )
    parser.add_argument(
        "--catch-up-freq",
        type=float,
        default=ExpertConfig.catch_up_freq,
        help="the labelling expert's gain far off its plan, rad/s (ExpertConfig.catch_up_freq)",
    )
    parser.add_argument(
        "--reactive-range",
        type=float,
        default=ExpertConfig.reactive_range_m,
        help="labels from the reactive expert that swerves this many metres before an obstacle "
        "(ExpertConfig.reactive_range_m; 0: the planned S-curve)",
    )
    parser.add_argument(
        "--rollouts",
        default=None,
        help="recorded rollouts directory (default: $DA_ENGINE_CACHE_DIR/rollouts)",
    )
    parser.add_argument(
        "--cache-dir", default=None, help="feature cache directory (default: $DA_ENGINE_CACHE_DIR/features)"
    )
    parser.add_argument("--init", default=None, help="checkpoint to continue from instead of fresh weights")
    parser.add_argument("--dagger-rounds", type=int, default=0, help="DAgger rounds after behaviour cloning")
    parser.add_argument("--dagger-episodes", type=int, default=32, help="policy-driven episodes per round")
    parser.add_argument(
        "--dagger-expert-prob", type=float, default=0.25, help="chance the expert drives a step"
    )
    parser.add_argument("--dagger-epochs", type=int, default=10, help="training epochs after each round")
    parser.add_argument(
        "--dagger-skip-episodes",
        type=int,
        default=0,
        help="training seeds to leave out before the first round (those an --init's rounds already drove)",
    )
    parser.add_argument(
        "--epochs",
        type=int,
        default=TrainConfig.epochs,
        help="behaviour-cloning epochs (0 with --init and --dagger-rounds: go straight to DAgger, the "
        "checkpoint driving the first round)",
    )
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--lr", type=float, default=TrainConfig.lr)
    parser.add_argument(
        "--self-distill",
        action="store_true",
        help="with --init: learn the checkpoint's own actions on the unedited features instead of the "
        "expert's labels (for --augment / --obstacle-swap fine-tunes that should keep its driving)",
    )
    parser.add_argument(
        "--teacher",
        default=None,
        metavar="CKPT",
        help="with --self-distill: learn this checkpoint's actions instead of --init's (same method and "
        "featurizer), e.g. the best-match reader a --temperature copy of it should drive like",
    )
    parser.add_argument(
        "--expert-maneuvers",
        nargs="+",
        default=(),
        choices=MANEUVERS,
        metavar="MANEUVER",
        help="with --self-distill: samples of these maneuvers (lane_stable, avoidance, recovery) keep the "
        "expert's labels; with --dagger-rounds each round distils the policy that starts it",
    )
    parser.add_argument(
        "--expert-skips-passes",
        type=int,
        default=TrainConfig.expert_skips_passes_steps,
        metavar="N",
        help="with --expert-maneuvers: samples that showed an obstacle in the frame's lower half in the last "
        "N control steps keep the --init policy's actions (the expert's recovery labels then teach the way "
        "back from an off-centre start, not the return after a pass)",
    )
    parser.add_argument(
        "--weight-decay", type=float, default=TrainConfig.weight_decay, help="Adam's (coupled)"
    )
    parser.add_argument(
        "--train-only",
        nargs="+",
        default=(),
        metavar="NAME",
        help="train only these parameters (names or prefixes, e.g. action_head); the rest stay frozen "
        "(no_fm's BatchNorm statistics still adapt)",
    )
    parser.add_argument(
        "--maneuver-weights",
        type=float,
        nargs=3,
        default=TrainConfig.maneuver_weights,
        metavar=("LANE_STABLE", "AVOIDANCE", "RECOVERY"),
        help="loss weight of samples by the expert's maneuver label",
    )
    parser.add_argument(
        "--obstacle-loss",
        type=float,
        default=TrainConfig.obstacle_loss_weight,
        help="weight of the auxiliary per-token obstacle loss (0: off; records label maps when on)",
    )
    parser.add_argument(
        "--concepts",
        nargs="+",
        default=None,
        metavar="WORD",
        help="ours: read each patch as its similarity to these concept words (the 'concepts' stem); "
        "'classes' is DriveWorld's classes in plain words (da_engine.world.CLASS_WORDS)",
    )
    parser.add_argument(
        "--gate-background",
        nargs="+",
        default=None,
        metavar="WORD",
        help="ours: match each patch to DriveWorld's class words and replace the tokens of patches whose "
        "best match is one of these words by a learned background token; 'roadside' is "
        + " ".join(f"'{word}'" for word in ROADSIDE_WORDS)
        + " (with --init: the checkpoint's weights, the gate put in front)",
    )
    parser.add_argument(
        "--gate-margin",
        type=float,
        default=PolicyConfig.gate_margin,
        help="--gate-background: gate a patch only when its best background word beats every other class "
        "word by more than this cosine",
    )
    parser.add_argument(
        "--gate-keep-obstacles",
        type=float,
        default=None,
        metavar="P",
        help="--gate-background: never gate a patch the obstacle head flags above probability P (an "
        "ungated pass first; needs --obstacle-loss or an --init checkpoint with an obstacle head)",
    )
    parser.add_argument(
        "--obstacle-channel",
        action="store_true",
        help="add the obstacle head's probability of each token (an ungated first pass on the unedited "
        "features) times a learned vector to the token (needs --obstacle-loss or an --init checkpoint "
        "with an obstacle head; with --init the vector starts at zero)",
    )
    parser.add_argument(
        "--obstacle-channel-lr-scale",
        type=float,
        default=TrainConfig.channel_lr_scale,
        metavar="F",
        help="the channel vector's learning rate is F times --lr",
    )
    parser.add_argument(
        "--memory-steps",
        type=int,
        default=None,
        metavar="N",
        help="give the policy a memory of where its obstacle head flagged in the last N control steps "
        "(`da_engine.policy.memory`; needs --obstacle-loss or an --init checkpoint with an obstacle head; "
        "with --init the memory starts silent)",
    )
    parser.add_argument("--seed", type=int, default=TrainConfig.seed, help="initialisation/shuffle seed")
    parser.add_argument("--dim", type=int, default=PolicyConfig.dim)
    parser.add_argument("--depth", type=int, default=PolicyConfig.depth)
    parser.add_argument("--heads", type=int, default=PolicyConfig.heads)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--out", required=True, help="checkpoint directory")
    return parser


def data_config_of(args: argparse.Namespace) -> DataConfig:
    """The rollouts a parsed command line trains on (what the manifest's ``data`` records)."""
    return DataConfig(
        args.scenario,
        args.train_episodes,
        args.val_episodes,
        args.horizon,
        args.data_seed,
        late_reaction_prob=args.late_reaction_prob,
        start_lateral_m=args.start_lateral,
        expert=ExpertConfig(catch_up_freq=args.catch_up_freq, reactive_range_m=args.reactive_range),
        record_obstacles=args.obstacle_loss > 0 or args.augment_keep_obstacles or args.obstacle_swap > 0,
    )


def _concept_policy(
    config: PolicyConfig, words: list[str], model: VisionLanguageModel, train: FeatureSet
) -> DrivingPolicy:
    """``--concepts``: a fresh policy whose stem reads each patch as its similarity to ``words``."""
    concepts = CLASS_WORDS if words == ["classes"] else tuple(words)
    policy = DrivingPolicy(replace(config, stem="concepts", concepts=concepts))
    policy.set_concept_basis(ConceptBank.from_model(model, concepts).embeddings)
    policy.set_action_stats(train.actions.float())
    return policy


def _initial_policy(path: str, method: str, featurizer: Featurizer, option: str = "--init") -> LoadedPolicy:
    """``--init`` (or ``--teacher``): a checkpoint trained for the same method and featurizer."""
    loaded = load_policy(path)
    if loaded.method != method or loaded.manifest["featurizer"] != featurizer.to_config():
        raise ValueError(
            f"{option} checkpoint {path} was trained for method {loaded.method!r} with featurizer "
            f"{loaded.manifest['featurizer']}; this run is {method!r} with {featurizer.to_config()}"
        )
    return loaded


def _extended(
    start: PolicyConfig | DrivingPolicy, option: str, **changes: Any
) -> PolicyConfig | DrivingPolicy:
    """``--obstacle-channel``, ``--memory-steps``: the config with ``changes``, or the checkpoint's weights
    with the parts they add (which start silent)."""
    config = start if isinstance(start, PolicyConfig) else start.config
    if not config.obstacle_head:
        raise ValueError(
            f"{option} reads the obstacle head: pass --obstacle-loss W > 0 or an --init checkpoint "
            "that has one"
        )
    if all(getattr(config, name) == value for name, value in changes.items()):
        return start
    if isinstance(start, PolicyConfig):
        return replace(start, **changes)
    policy = DrivingPolicy(replace(config, **changes))
    policy.load_state_dict({**policy.state_dict(), **start.state_dict()})
    return policy


def _print_metrics(metrics: dict[str, float]) -> None:
    print(json.dumps({k: round(v, 5) for k, v in metrics.items()}), flush=True)


def run(args: argparse.Namespace, argv: Sequence[str]) -> Path:
    if args.epochs == 0 and (args.init is None or args.dagger_rounds < 1):
        raise ValueError("--epochs 0 skips behaviour cloning: it needs --init and --dagger-rounds >= 1")
    if args.self_distill and (args.init is None or (args.dagger_rounds > 0 and not args.expert_maneuvers)):
        raise ValueError(
            "--self-distill learns the --init checkpoint's actions: it needs --init, and DAgger rounds only "
            "with --expert-maneuvers (otherwise the expert's labels of the visited states go unused)"
        )
    if args.teacher is not None and (not args.self_distill or args.dagger_rounds > 0):
        raise ValueError(
            "--teacher's actions are the targets of --self-distill: pass --self-distill, and no "
            "--dagger-rounds (each round distils the policy that starts it)"
        )
    if args.memory_steps and args.dagger_rounds > 0:
        raise ValueError("--memory-steps: DAgger rollouts keep no memory; pass --dagger-rounds 0")
    if args.dagger_skip_episodes < 0:
        raise ValueError(f"--dagger-skip-episodes: expected a count >= 0, got {args.dagger_skip_episodes}")
    configure_cpu(args.threads)
    out = Path(args.out)
    data_config = data_config_of(args)
    train_config = TrainConfig(
        # --epochs 0 runs no behaviour-cloning epoch; the rounds train --dagger-epochs each.
        epochs=args.epochs or args.dagger_epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        trainable=tuple(args.train_only),
        self_distill=args.self_distill,
        expert_maneuvers=tuple(args.expert_maneuvers),
        expert_skips_passes_steps=args.expert_skips_passes,
        seed=args.seed,
        augment_prob=args.augment_prob,
        augment_keeps_obstacles=args.augment_keep_obstacles,
        maneuver_weights=tuple(args.maneuver_weights),
        obstacle_loss_weight=args.obstacle_loss,
        obstacle_swap_prob=args.obstacle_swap,
        obstacle_swap_cover=args.obstacle_swap_cover,
        channel_lr_scale=args.obstacle_channel_lr_scale,
        steps_per_sample=data_config.collect_config().frame_stride,
    )
    model = None
    if args.method != "no_fm":
        from da_engine.models import load_model

        model = load_model(args.model)
    augment, augment_config = None, None
    if args.augment is not None:
        augment, augment_config = transform_from_spec(args.augment, model, "--augment")
    options = {
        name: getattr(args, name) for name in ("layer", "stride", "fovea") if getattr(args, name) is not None
    }
    if options and args.method not in ("ours", "ivit"):
        raise ValueError(
            f"--layer, --stride and --fovea apply to the methods ours and ivit, not {args.method!r}"
        )
    if args.concepts is not None and args.method != "ours":
        raise ValueError(f"--concepts needs text-aligned patch features: method 'ours', not {args.method!r}")
    if args.gate_background is not None and (args.method != "ours" or args.concepts is not None):
        raise ValueError("--gate-background needs the raw text-aligned patch features of method 'ours'")
    if args.gate_keep_obstacles is not None and args.gate_background is None:
        raise ValueError("--gate-keep-obstacles is an exception to the gate: pass --gate-background too")
    if args.obstacle_swap > 0 and args.method not in ("ours", "mf"):
        raise ValueError(
            f"--obstacle-swap paints text-aligned features: method ours or mf, not {args.method!r}"
        )
    if args.obstacle_swap_with is not None and args.obstacle_swap <= 0:
        raise ValueError("--obstacle-swap-with is what --obstacle-swap paints with: pass --obstacle-swap P")
    if args.obstacle_swap_cover != TrainConfig.obstacle_swap_cover and args.obstacle_swap <= 0:
        raise ValueError("--obstacle-swap-cover picks what --obstacle-swap paints: pass --obstacle-swap P")
    swap_words = background_words(args.obstacle_swap_with or ["roadside"], "--obstacle-swap-with")
    if args.concepts is not None and args.init is not None:
        raise ValueError("--concepts builds a fresh stem, --init continues a checkpoint's own: pass one")
    if args.fovea is not None:
        options["fovea_zoom"] = args.fovea_zoom
    featurizer = build_featurizer(args.method, model, **options)
    rollouts_dir = Path(args.rollouts) if args.rollouts else work_dir() / "rollouts"
    train_rollouts, val_rollouts, data_info = collect_dataset(data_config, rollouts_dir)
    cache_dir = Path(args.cache_dir) if args.cache_dir else work_dir() / "features"
    started = time.perf_counter()
    train = featurize_rollouts(featurizer, train_rollouts, cache_dir)
    val = featurize_rollouts(featurizer, val_rollouts, cache_dir)
    featurize_s = time.perf_counter() - started
    start: PolicyConfig | DrivingPolicy = policy_config_for(
        args.method,
        train,
        dim=args.dim,
        depth=args.depth,
        heads=args.heads,
        obstacle_head=args.obstacle_loss > 0,
    )
    if model is not None and args.concepts is not None:
        start = _concept_policy(start, args.concepts, model, train)
    init = None
    if args.init is not None:
        loaded = _initial_policy(args.init, args.method, featurizer)
        start = loaded.policy
        init = source_entry(loaded.manifest)  # the chain of commands that rebuilds this checkpoint
    teacher, teacher_entry = None, None
    if args.teacher is not None:
        taught_by = _initial_policy(args.teacher, args.method, featurizer, "--teacher")
        teacher, teacher_entry = taught_by.policy, source_entry(taught_by.manifest)
    if args.obstacle_channel:
        start = _extended(start, "--obstacle-channel", obstacle_channel=True)
    if args.memory_steps is not None:
        start = _extended(start, "--memory-steps", memory_steps=args.memory_steps)
    if model is not None and args.gate_background is not None:
        start = add_background_gate(
            start, args.gate_background, args.gate_margin, model, train, args.gate_keep_obstacles
        )
    appearances = None
    if model is not None and args.obstacle_swap > 0:
        grid_of = start if isinstance(start, DrivingPolicy) else DrivingPolicy(start)
        exclude = obstacle_targets(train, grid_of, 1e-9)
        appearances = features_matching(train, model, exclude, swap_words)
    started = time.perf_counter()
    dagger: list[dict[str, Any]] = []

    def write(result: TrainResult, stage: str) -> None:
        # Written after every stage, so a long DAgger run always leaves its latest policy behind.
        manifest = {
            "method": args.method,
            "model_id": model.model_id if model is not None else None,
            "featurizer": featurizer.to_config(),
            "frame_size": list(train.frame_size),
            "text_aligned": train.text_aligned,
            "command": "python -m da_engine.policy.train " + shlex.join(argv),
            "code_version": git_commit() or "unknown",
            "stage": stage,
            "data": {**data_info, "train_samples": len(train), "val_samples": len(val)},
            "dagger": {
                "expert_prob": args.dagger_expert_prob,
                "epochs": args.dagger_epochs,
                "skip_episodes": args.dagger_skip_episodes,
                "rounds": dagger,
            },
            "data_seed": data_config.data_seed,
            "train_config": asdict(train_config),
            "augment": augment_config,
            "obstacle_swap_words": list(swap_words) if args.obstacle_swap > 0 else None,
            "init": init,
            "teacher": teacher_entry,
            "metrics": {
                **result.metrics,
                "best_epoch": result.best_epoch,
                "epochs_run": len(result.history),
                "featurize_s": round(featurize_s, 1),
                "train_s": round(time.perf_counter() - started, 1),
            },
            # Per-epoch metrics of this stage: learning curves to compare settings at equal epochs.
            "history": [{k: round(v, 5) for k, v in epoch.items()} for epoch in result.history],
        }
        save_checkpoint(out, result.policy, manifest)
        loss = result.metrics["val_loss"]
        print(f"wrote {out} ({stage}, best epoch {result.best_epoch}, val_loss {loss:.4f})")

    if args.epochs > 0:
        result = train_policy(start, train, val, train_config, augment, _print_metrics, appearances, teacher)
        write(result, "behaviour cloning")
        policy = result.policy
    else:
        assert isinstance(start, DrivingPolicy)  # --epochs 0 is refused without --init
        policy = start
    for round_index in range(args.dagger_rounds):
        # DAgger: the policy drives fresh training episodes (next seeds of the data seed's block), the
        # expert labels them, and training continues on everything gathered so far.
        first = args.train_episodes + args.dagger_skip_episodes + round_index * args.dagger_episodes
        seeds = train_seeds(args.data_seed, first + args.dagger_episodes)[first:]
        visited = collect_policy_rollouts(
            policy,
            featurizer,
            data_info["scenario"],
            seeds,
            data_config.collect_config(),
            args.dagger_expert_prob,
        )
        train = FeatureSet.concatenate([train, featurize_rollouts(featurizer, visited, cache_dir)])
        result = train_policy(
            policy,
            train,
            val,
            replace(train_config, epochs=args.dagger_epochs),
            augment,
            _print_metrics,
            appearances,
        )
        dagger.append({"seeds": [seeds.start, seeds.stop], "frames": len(visited), **result.metrics})
        write(result, f"dagger round {round_index + 1}/{args.dagger_rounds}")
        policy = result.policy
    return out


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    run(build_parser().parse_args(argv), argv)


if __name__ == "__main__":
    main()
