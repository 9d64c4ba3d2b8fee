"""Why a policy fails in closed loop: each failure's last seconds beside the privileged expert.

    python -m da_engine.policy.diagnose CHECKPOINT [--scenario ID] [--trials 64] [--lead-steps 20] [--out F]

Drives the checkpoint on the model-selection seeds (never an evaluation seed, as
`da_engine.policy.select` does), records the rollout together with what the expert would have
commanded in every state the policy reached, and reports

- the closed-loop curvature error |policy - expert| per maneuver label, over the steps driven;
- for every failed trial its last ``--lead-steps`` steps: maneuver, distance along the road to the
  nearest obstacle not yet passed, the lateral gap to it, the policy's and the expert's curvature;
- for every collision whether the policy *gave clearance back*: the largest lateral gap of the lead-up
  exceeds the gap at the collision by more than ``--margin`` metres (it had swerved far enough and
  steered back while still beside the obstacle), or *never swerved enough* (the gap only grew, too
  little or too late).

Prints one JSON object; ``--out`` also writes it to a file.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from da_engine.evaluate import MANEUVERS, ScenarioResult
from da_engine.policy.select import drive_selection_episodes
from da_engine.runtime import configure_cpu


def curvature_error_by_maneuver(run: ScenarioResult) -> dict[str, float | None]:
    """Mean |policy - expert| curvature (1/m) over the steps each trial drove, per maneuver label."""
    rollout = run.rollout
    if rollout is None or rollout.expert_actions is None:
        raise ValueError("the rollout has no expert actions: run closed_loop with record=True on DriveWorld")
    error = np.abs(rollout.actions[..., 0] - rollout.expert_actions[..., 0])
    out: dict[str, float | None] = {}
    for maneuver in MANEUVERS:
        # The maneuver label of step t describes the state after it; the command came before: close enough
        # for a per-phase average, and the only label the rollout has.
        steps = rollout.alive & (rollout.maneuvers == maneuver)
        out[maneuver] = round(float(error[steps].mean()), 5) if steps.any() else None
    return out


def failure_lead_up(run: ScenarioResult, trial: int, lead_steps: int, margin_m: float) -> dict[str, Any]:
    """The steps before one trial's failure and, for a collision, how the clearance evolved."""
    rollout = run.rollout
    assert rollout is not None and rollout.expert_actions is not None
    last = int(run.failure_step[trial]) - 1  # rollout row of the failing step
    rows = range(max(0, last - lead_steps + 1), last + 1)
    ahead = rollout.ego["obstacle_ahead_m"][:, trial]
    gap = rollout.ego["obstacle_gap_m"][:, trial]
    steps = [
        {
            "step": t + 1,
            "maneuver": str(rollout.maneuvers[t, trial]),
            "obstacle_ahead_m": _rounded(ahead[t], 2),
            "obstacle_gap_m": _rounded(gap[t], 2),
            "lateral_offset_m": _rounded(rollout.ego["lateral_offset"][t, trial], 2),
            "curvature": round(float(rollout.actions[t, trial, 0]), 4),
            "expert_curvature": round(float(rollout.expert_actions[t, trial, 0]), 4),
        }
        for t in rows
    ]
    report: dict[str, Any] = {
        "trial": int(trial),
        "seed": int(run.seeds[trial]),
        "failure_step": last + 1,
        "reason": str(run.failure_reason[trial]),
        "maneuver": str(run.failure_maneuver[trial]),
        "steps": steps,
    }
    if report["reason"] == "collision":
        # Only the approach to the obstacle that was hit: walking back from the collision its distance
        # grows step by step; it drops where the previous obstacle was still the nearest one.
        hit_ahead = ahead[last]
        same = [last]
        while same[0] - 1 in rows and ahead[same[0] - 1] >= ahead[same[0]]:
            same.insert(0, same[0] - 1)
        clearance = np.abs(gap[same])
        peak = same[int(clearance.argmax())]
        given_back = float(clearance.max() - abs(gap[last]))
        report["collision"] = {
            "ahead_m": _rounded(hit_ahead, 2),
            "gap_m": _rounded(gap[last], 2),
            "peak_gap_m": _rounded(gap[peak], 2),
            "peak_ahead_m": _rounded(ahead[peak], 2),
            "kind": "gave clearance back" if given_back > margin_m else "never swerved enough",
        }
    return report


def diagnose(
    checkpoint: str, scenario: str, trials: int, lead_steps: int = 20, margin_m: float = 0.2
) -> dict[str, Any]:
    result = drive_selection_episodes(checkpoint, scenario, trials, record=True)
    (run,) = result.scenarios
    failures = [
        failure_lead_up(run, trial, lead_steps, margin_m) for trial in np.flatnonzero(run.failure_step > 0)
    ]
    kinds = [f["collision"]["kind"] for f in failures if "collision" in f]
    return {
        "checkpoint": checkpoint,
        "scenario": run.scenario,
        "trials": trials,
        "soft_success": round(run.mean, 4),
        "failures_by_maneuver": run.failures_by_maneuver,
        "failures_by_reason": run.failures_by_reason,
        "curvature_error_by_maneuver": curvature_error_by_maneuver(run),
        "collisions": {kind: kinds.count(kind) for kind in ("gave clearance back", "never swerved enough")},
        "failures": failures,
        "wall_s": round(result.wall_s, 1),
    }


def _rounded(value: float, digits: int) -> float | None:
    return round(float(value), digits) if np.isfinite(value) else None


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(
        prog="python -m da_engine.policy.diagnose", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("checkpoint", help="checkpoint directory or shipped policy name")
    parser.add_argument("--scenario", default="ID", help="scenario code (default: the ID scenario)")
    parser.add_argument("--trials", type=int, default=64, help="model-selection episodes")
    parser.add_argument("--lead-steps", type=int, default=20, help="control steps shown before each failure")
    parser.add_argument(
        "--margin", type=float, default=0.2, help="lateral gap (m) given back that counts as steering back"
    )
    parser.add_argument("--out", default=None, help="also write the report to this JSON file")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.lead_steps < 1 or args.margin < 0:
        parser.error("--lead-steps must be >= 1 and --margin >= 0")
    configure_cpu(args.threads)
    report = diagnose(args.checkpoint, args.scenario, args.trials, args.lead_steps, args.margin)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return report


if __name__ == "__main__":
    main()
