"""Shared parts of the paper's experiment scripts (`bench/paper_*.py`).

Each script is thin: parse `paper_parser` options, evaluate through `Resources` (shipped or given
policies, their foundation model loaded once), keep finished cells in a `Checkpoint` (so a long
background run resumes where it stopped), then `write_report` the markdown + JSON + PNG under
``bench/results/paper/``, next to the paper's own numbers (`PAPER_*`, from `/work/shared/ANCHORS.md`
and the paper's tables).

Evaluation seeds: trials use reset seeds ``--seed .. --seed + trials - 1`` (default 0..99), checked by
`closed_loop` against the policy package's reserved training/validation ranges
(`da_engine.policy.seeds`), so no evaluation episode was trained on or used for model selection.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from bench.machine import cpu_model
from da_engine.evaluate import SHARDS_HELP, ClosedLoopResult, closed_loop
from da_engine.latent import ConceptBank
from da_engine.policy.checkpoint import MANIFEST, SHIPPED_DIR, LoadedPolicy, load_policy, resolve_policy_path
from da_engine.policy.featurizers import Featurizer, LatentTransform
from da_engine.runtime import configure_cpu
from da_engine.world.scenario import PAPER_SCENARIOS, REAL_CAR_SCENARIOS

RESULTS_DIR = Path(__file__).resolve().parent / "results" / "paper"
RUNS_DIR = Path(__file__).resolve().parent.parent / "runs" / "paper"
METHODS = ("no_fm", "mf", "ivit", "ours")
QUICK_ROWS = ("ID", "RSDNC", "USDDA")  # ID, one rural and one urban OOD row

# --- the paper's numbers ----------------------------------------------------------------------------
# Table I (OOD soft success), by method and row label of `PAPER_SCENARIOS`.
_OOD_ROWS = tuple(PAPER_SCENARIOS)
PAPER_OOD: dict[str, dict[str, float]] = {
    method: dict(zip(_OOD_ROWS, values, strict=True))
    for method, values in {
        "no_fm": (1.00, 0.84, 0.30, 0.90, 0.14, 0.85, 0.29, 0.87, 0.15, 0.55, 0.69, 0.45, 0.58, 0.66, 0.45),
        "mf": (0.72, 0.42, 0.35, 0.74, 0.42, 0.39, 0.39, 0.71, 0.45, 0.50, 0.43, 0.42, 0.50, 0.43, 0.36),
        "ivit": (1.00, 0.86, 0.80, 0.95, 0.88, 0.89, 0.59, 0.95, 0.87, 0.77, 0.81, 0.81, 0.80, 0.83, 0.86),
        "ours": (1.00, 0.96, 0.89, 0.91, 0.96, 0.95, 0.85, 0.88, 0.95, 0.62, 0.81, 0.78, 0.64, 0.78, 0.81),
    }.items()
}
# Table II: threshold (None = "null", pure text features) -> soft success.
PAPER_CROSS_MODAL: dict[float | None, float] = {
    None: 0.657,
    0.03: 0.658,
    0.05: 0.661,
    0.08: 0.751,
    0.10: 0.826,
    0.20: 0.984,
    float("inf"): 1.000,
}
# Table III: performance and failure rate at each maneuver.
PAPER_DEBUG: dict[str, dict[str, float]] = {
    "image features": {"soft_success": 1.000, "lane_stable": 0.000, "avoidance": 0.000, "recovery": 0.000},
    "car, road, tree, sky": {
        "soft_success": 0.267,
        "lane_stable": 0.149,
        "avoidance": 0.453,
        "recovery": 0.117,
    },
    "+ car & road, dark": {
        "soft_success": 0.536,
        "lane_stable": 0.028,
        "avoidance": 0.381,
        "recovery": 0.056,
    },
    "+ car exterior parts": {
        "soft_success": 0.657,
        "lane_stable": 0.040,
        "avoidance": 0.237,
        "recovery": 0.074,
    },
}
# Table IV: OOD soft-success change from language augmentation (fractions), "All" = mean.
PAPER_AUGMENT: dict[str, float] = {
    "RSDDC": 0.0343,
    "RSDNC": -0.0249,
    "RFDDC": 0.0832,
    "RWSDC": 0.0312,
    "RSDDA": -0.0048,
    "RSDNA": -0.0509,
    "RFDDA": 0.0983,
    "RWSDA": 0.0102,
    "USDDC": 0.1249,
    "USRDC": 0.1444,
    "USDNC": 0.1080,
    "USDDA": -0.0065,
    "USRDA": 0.1308,
    "USDNA": 0.1275,
    "All": 0.0547,
}
# Real-car table: crashes out of 10 per obstacle (row labels of `REAL_CAR_SCENARIOS`).
PAPER_OBSTACLES: dict[str, dict[str, int]] = {
    "no_fm": {"Pedestrian": 8, "Roadblock": 9, "Cone": 10, "Chair": 9, "House": 10},
    "ours": {"Pedestrian": 0, "Roadblock": 0, "Cone": 0, "Chair": 0, "House": 1},
}
assert set(PAPER_OBSTACLES["ours"]) == set(REAL_CAR_SCENARIOS)


def ood_rows(quick: bool) -> list[str]:
    return list(QUICK_ROWS if quick else PAPER_SCENARIOS)


# --- command line ------------------------------------------------------------------------------------
def paper_parser(name: str, doc: str | None, trials: int = 100) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"python -m bench.{name}", description=(doc or "").split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=trials, help="closed-loop trials per scenario")
    parser.add_argument("--horizon", type=float, default=20.0, help="trial length (s)")
    parser.add_argument("--seed", type=int, default=0, help="first evaluation reset seed")
    parser.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="METHOD=PATH",
        help="checkpoint directory for a method instead of the shipped policy (repeatable)",
    )
    parser.add_argument("--model", default=None, help="foundation model id (default: the policy's own)")
    parser.add_argument("--quick", action="store_true", help="smoke run: few trials, short horizon, few rows")
    parser.add_argument("--out-dir", default=str(RESULTS_DIR), help="where the md/json/png go")
    parser.add_argument("--checkpoint", default=None, help="resume file (default: runs/paper/<name>.json)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--shards", type=int, default=1, help=SHARDS_HELP)
    return parser


def parse(
    parser: argparse.ArgumentParser, argv: Sequence[str] | None, quick_trials: int = 4
) -> argparse.Namespace:
    """Parse, validate, and shrink trials/horizon under ``--quick`` (unless given explicitly)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv
    if args.quick:
        args.trials = args.trials if "--trials" in argv else quick_trials
        args.horizon = args.horizon if "--horizon" in argv else 3.0
    if args.trials < 1 or args.horizon <= 0:
        raise ValueError(f"--trials must be >= 1 and --horizon > 0, got {args.trials} and {args.horizon}")
    overrides = {}
    for item in args.policy:
        method, sep, path = item.partition("=")
        if not sep or not method or not path:
            raise ValueError(f"--policy must look like METHOD=PATH (e.g. ours=runs/ours), got {item!r}")
        overrides[method] = path
    args.policy = overrides
    configure_cpu(args.threads)
    return args


# --- policies, models, evaluation ---------------------------------------------------------------------
class Resources:
    """Policies by method (``--policy`` override or the shipped one) and their models, each loaded once."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self._models: dict[str, Any] = {}
        self._policies: dict[str, tuple[LoadedPolicy, Featurizer]] = {}

    def model(self, model_id: str | None = None) -> Any:
        from da_engine.models import load_model

        model_id = model_id or self.args.model or "mini"
        if self.args.model is not None and model_id != self.args.model:
            raise ValueError(f"--model is {self.args.model!r} but the policy was trained on {model_id!r}")
        if model_id not in self._models:
            self._models[model_id] = load_model(model_id)
        return self._models[model_id]

    def available(self, method: str) -> bool:
        try:
            self.policy(method)
        except ValueError:
            return False
        return True

    def policy(self, method: str) -> tuple[LoadedPolicy, Featurizer]:
        if method not in self._policies:
            loaded = load_policy(self.args.policy.get(method, method))
            model_id = loaded.manifest["featurizer"].get("model_id")
            featurizer = loaded.featurizer(self.model(model_id) if model_id else None)
            self._policies[method] = (loaded, featurizer)
        return self._policies[method]

    def bank(self, concepts: Sequence[str], method: str = "ours") -> ConceptBank:
        """Concept text features from the model that feeds ``method``'s policy."""
        return ConceptBank.from_model(self.policy(method)[1].model, list(concepts))

    def evaluate(
        self,
        method: str,
        scenarios: Sequence[Any],
        transform: LatentTransform | None = None,
        trials: int | None = None,
    ) -> ClosedLoopResult:
        loaded, featurizer = self.policy(method)
        if hasattr(transform, "reset"):
            transform.reset()  # every evaluation sees the same random stream
        return closed_loop(
            loaded.policy,
            featurizer,
            list(scenarios),
            trials=trials or self.args.trials,
            horizon_s=self.args.horizon,
            latent_transform=transform,
            seed=self.args.seed,
            frame_size=loaded.frame_size,
            shards=self.args.shards,
            shard_workers="processes",
        )

    def provenance(self) -> dict[str, Any]:
        return {
            method: {"sha256": loaded.manifest["sha256"], "command": loaded.manifest.get("command")}
            for method, (loaded, _) in self._policies.items()
        }


def policy_fingerprints(overrides: dict[str, str]) -> dict[str, str]:
    """What every policy a run may load is (the shipped ones, as overridden by ``--policy``): weights and
    config. A resume file written for other policies, e.g. before a shipped policy was replaced (the
    same weights with another config included), is not reused."""
    directories = {path.name: path for path in SHIPPED_DIR.iterdir() if (path / MANIFEST).exists()}
    directories.update({method: resolve_policy_path(path) for method, path in overrides.items()})
    fingerprints = {}
    for method, directory in sorted(directories.items()):
        manifest = json.loads((directory / MANIFEST).read_text())
        what = [manifest["sha256"], manifest["policy_config"], manifest["featurizer"]]
        fingerprints[method] = hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]
    return fingerprints


class Checkpoint:
    """Finished cells of a long run as JSON, keyed by name; reruns with the same settings skip them."""

    def __init__(self, name: str, args: argparse.Namespace) -> None:
        default = RUNS_DIR / f"{name}{'-quick' if args.quick else ''}.json"
        self.path = Path(args.checkpoint) if args.checkpoint else default
        # Cells only transfer between runs with the same evaluation settings.
        self.settings = {
            "trials": args.trials,
            "horizon": args.horizon,
            "seed": args.seed,
            "policy": args.policy,
            "policies": policy_fingerprints(args.policy),
        }
        self.cells: dict[str, Any] = {}
        if self.path.exists():
            stored = json.loads(self.path.read_text())
            if stored.get("settings") == self.settings:
                self.cells = stored["cells"]

    def get(self, key: str, compute: Callable[[], Any]) -> Any:
        if key not in self.cells:
            started = time.perf_counter()
            value = compute()
            print(f"  {key}: done in {time.perf_counter() - started:.1f}s", flush=True)
            self.cells[key] = value
            self.path.parent.mkdir(parents=True, exist_ok=True)
            partial = self.path.with_suffix(".partial")
            partial.write_text(json.dumps({"settings": self.settings, "cells": self.cells}))
            partial.replace(self.path)
        return self.cells[key]


def summary_of(result: ClosedLoopResult) -> dict[str, Any]:
    """What a checkpoint keeps of a closed-loop result: scores, failure counts and each trial's soft
    success (for intervals over rows, `bootstrap_interval`), no per-step logs."""
    return {
        "soft_success": result.mean,
        "soft_success_ci95": list(result.interval()),
        "per_trial_soft_success": [r.soft_success.tolist() for r in result.scenarios],
        "by_scenario": result.by_scenario(),
        "failures_by_maneuver": result.failures_by_maneuver,
        "failures_by_reason": result.failures_by_reason,
        "success_rate": [r.success_rate for r in result.scenarios],
        "wall_s": result.wall_s,
    }


def sum_counts(counts: Sequence[dict[str, int]]) -> dict[str, int]:
    """Key-wise sum of failure-count dicts."""
    total: dict[str, int] = {}
    for count in counts:
        for key, value in count.items():
            total[key] = total.get(key, 0) + value
    return total


# --- output ----------------------------------------------------------------------------------------------
def fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
    }


def write_report(
    name: str,
    args: argparse.Namespace,
    title: str,
    body: str,
    payload: dict[str, Any],
    started: float,
    plot: Callable[[Path], None] | None = None,
) -> dict[str, Path]:
    """Write ``<name>.md`` (title, settings, body), ``<name>.json`` and, with ``plot``, ``<name>.png``."""
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter() - started
    settings = {
        "command": f"python -m bench.{name} " + shlex.join(args.argv),
        "quick": args.quick,
        "trials": args.trials,
        "horizon_s": args.horizon,
        "evaluation_seeds": [args.seed, args.seed + args.trials - 1],
        "wall_s": round(wall, 1),
        "machine": machine(),
    }
    paths = {"md": out / f"{name}.md", "json": out / f"{name}.json"}
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        paths["png"] = out / f"{name}.png"
        plot(paths["png"])
    header = [
        f"# {title}",
        "",
        f"`{settings['command']}` — {'QUICK SMOKE RUN, not the experiment; ' if args.quick else ''}"
        f"{args.trials} trials x {args.horizon:g} s per cell, evaluation seeds "
        f"{args.seed}..{args.seed + args.trials - 1}, wall {wall:.0f} s on {settings['machine']['platform']} "
        f"({settings['machine']['cpu_count']} CPUs).",
        "",
    ]
    paths["md"].write_text("\n".join(header) + body.rstrip() + "\n")
    paths["json"].write_text(json.dumps({"settings": settings, **payload}, indent=2, default=str) + "\n")
    print(body)
    print(f"wrote {', '.join(str(p) for p in paths.values())} ({wall:.0f} s)")
    return paths
