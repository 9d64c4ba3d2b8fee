"""DriveWorld benchmark: rendering / stepping throughput and expert soft success per paper scenario.

    python -m bench.world [--trials 100] [--threads 1] [--repeats 20]

Throughput, for the renderer alone and for full env steps (dynamics, expert action, failures, info,
one batched render), at batch 1 and 64, with and without label maps: frames per second of wall time,
best and median of `--repeats` samples (the machine is shared, so the best sample is the least
disturbed one), and frames per CPU second of this process (single-threaded, little affected by other
load). One torch thread by default: on 2 shared cores a second thread only adds contention. Expert
soft success runs `--trials` episodes per paper scenario (20 s, 10 Hz) from the lane centre and from
perturbed starts (+-1 m, +-0.04 rad).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from da_engine.runtime import configure_cpu
from da_engine.world import PAPER_SCENARIOS, Renderer, WorldConfig, build_world
from da_engine.world.env import DriveWorld
from da_engine.world.failures import FAILURES
from da_engine.world.sim import DrivingSim, SimConfig

RESULTS = Path(__file__).parent / "results" / "world.json"
TARGET_FPS = 500.0  # at batch 64, 96x160, with actors
TARGET_SOFT_SUCCESS = 0.98


def _timed(call, batch: int, repeats: int) -> dict[str, float]:
    """Frames/s of `call(k)` (one batched render or step): best and median wall, best process CPU.

    One sample is one call at batch 64 (16 calls at batch 1, too short to time alone); the best of many
    short samples is the least disturbed measurement on a shared machine.
    """
    calls = max(1, 16 // batch)
    call(0)  # warm-up
    wall, cpu = [], []
    for r in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        for k in range(calls):
            call(1 + r * calls + k)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    frames = batch * calls
    return {
        "fps": round(frames / min(wall), 1),
        "fps_median": round(frames / float(np.median(wall)), 1),
        "fps_cpu_time": round(frames / min(cpu), 1),
    }


def render_fps(batch: int, labels: bool, repeats: int) -> dict[str, float]:
    rows = list(PAPER_SCENARIOS.values())
    scenarios = [rows[i % len(rows)] for i in range(batch)]
    world = build_world(scenarios, list(range(batch)), WorldConfig())
    renderer = Renderer()
    s0 = np.full(batch, 60.0)

    def call(k: int) -> None:
        s = s0 + 0.5 * k  # drive along so every frame differs
        x, y, h = world.road.offset_point(s, -world.road.half_width / 2)
        renderer.render(world, x, y, h, s, frame_seed=np.full(batch, k), labels=labels)

    return _timed(call, batch, repeats)


def step_fps(batch: int, labels: bool, repeats: int) -> dict[str, float]:
    env = DriveWorld(list(PAPER_SCENARIOS.values()), num_envs=batch, render_labels=labels)
    env.reset(seed=0)

    def call(k: int) -> None:
        env.step(env.expert_action())

    return _timed(call, batch, repeats)


def expert_soft_success(trials: int, perturbed: bool) -> dict[str, dict[str, object]]:
    cfg = SimConfig(start_lateral_m=1.0 if perturbed else 0.0, start_heading_rad=0.04 if perturbed else 0.0)
    labels = list(PAPER_SCENARIOS)
    sim = DrivingSim(cfg)
    sim.start(
        [PAPER_SCENARIOS[label] for label in labels for _ in range(trials)],
        [1000 * i + t for i in range(len(labels)) for t in range(trials)],
    )
    for _ in range(cfg.horizon_steps):
        sim.step(sim.expert_action(), sim.failed_at < 0)
    progress = sim.progress()
    out = {}
    for i, label in enumerate(labels):
        part = slice(i * trials, (i + 1) * trials)
        counts = np.bincount(sim.failure[part], minlength=len(FAILURES))
        out[label] = {
            "code": PAPER_SCENARIOS[label].code,
            "soft_success": float(progress[part].mean()),
            "failures": {FAILURES[k]: int(c) for k, c in enumerate(counts) if k and c},
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="DriveWorld benchmark")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    configure_cpu(args.threads)

    throughput = []
    for kind, fn in (("render", render_fps), ("env step", step_fps)):
        for batch in (1, 64):
            for labels in (False, True):
                row = {"what": kind, "batch": batch, "labels": labels}
                throughput.append(row | fn(batch, labels, args.repeats))
    success = {
        "lane_centre_start": expert_soft_success(args.trials, False),
        "perturbed_start": expert_soft_success(args.trials, True),
    }

    print(
        f"DriveWorld throughput (96x160, {args.threads} torch thread(s), {args.repeats} samples; "
        f"target >= {TARGET_FPS:.0f} fps at batch 64)"
    )
    print(f"{'what':<10} {'batch':>5} {'labels':>7} {'best fps':>9} {'median':>8} {'per CPU s':>10}")
    for row in throughput:
        print(
            f"{row['what']:<10} {row['batch']:>5} {row['labels']!s:>7} {row['fps']:>9.1f} "
            f"{row['fps_median']:>8.1f} {row['fps_cpu_time']:>10.1f}"
        )
    print(f"\nExpert soft success, {args.trials} trials per paper scenario (target >= {TARGET_SOFT_SUCCESS})")
    print(f"{'row':<6} {'code':<42} {'centre start':>12} {'perturbed':>10}")
    for label in PAPER_SCENARIOS:
        a, b = success["lane_centre_start"][label], success["perturbed_start"][label]
        print(f"{label:<6} {a['code']:<42} {a['soft_success']:>12.4f} {b['soft_success']:>10.4f}")
    worst = min(v["soft_success"] for part in success.values() for v in part.values())
    render64 = [r for r in throughput if r["what"] == "render" and r["batch"] == 64]
    best64 = min(r["fps"] for r in render64)
    cpu64 = min(r["fps_cpu_time"] for r in render64)
    result = {
        "benchmark": "world",
        "threads": args.threads,
        "repeats": args.repeats,
        "trials": args.trials,
        "machine": {
            "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(),
            "platform": platform.platform(),
            "torch": torch.__version__,
        },
        "throughput": throughput,
        "expert_soft_success": success,
        "targets": {
            "render_fps_batch64": TARGET_FPS,
            "render_fps_batch64_best_wall": best64,
            "render_fps_batch64_per_cpu_second": cpu64,
            "render_target_met": best64 >= TARGET_FPS,
            "expert_soft_success": TARGET_SOFT_SUCCESS,
            "expert_worst": worst,
            "expert_target_met": worst >= TARGET_SOFT_SUCCESS,
        },
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1))
    print(f"\nwrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
