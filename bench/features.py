"""Dense-feature cost: plain forward vs batched `masked` vs the naive per-patch reference.

    python -m bench.features [--model random:clip-b16] [--repeats 5] [--threads N] [--device cpu]

For each frame setup (224x224 at stride 16, 96x160 at stride 8) it times, as medians over
`--repeats` runs:

- `plain`: one forward of the image tower on the same token grid (patch embedding at that stride,
  all layers, head): the unit everything is compared to;
- `masked l=L`: `dense(method="masked")` for all N patches, masking the last layer (the class-row
  fast path); target masked/plain <= 1.2;
- `naive l=L`: `dense_reference`, one full forward per patch (timed once: it is N forwards already);
  target naive/masked >= 50;
- `masked l=L-1`: exact deep masking, chunked with `max_batch` (per-target passes through the last
  two layers).

The plain and masked cases run interleaved, so load from other jobs on a shared machine hits them
alike and their ratio stays meaningful even when the absolute times drift.

Peak memory is measured separately, each case in a fresh subprocess with glibc's mmap threshold
pinned (so freed activations go back to the OS and the resident-set high-water mark tracks the
tensors): the peak RSS growth during one call, above the loaded model and inputs. The naive
reference runs one target at a time through the same modules, so its peak equals `plain`'s by
construction and is not re-measured. Writes `bench/results/features.json`.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from bench.machine import cpu_model
from da_engine.features import dense, dense_reference
from da_engine.models import VisionLanguageModel, load_model, run_layer

RESULTS = Path(__file__).resolve().parent / "results"
SETUPS: tuple[tuple[tuple[int, int], int], ...] = (((224, 224), 16), ((96, 160), 8))
MAX_BATCH = 32
TARGET_RATIO = 1.2
TARGET_SPEEDUP = 50.0
CASES = ("plain", "masked_L", "masked_Lm1")


def plain_forward(model: VisionLanguageModel, frames: torch.Tensor, stride: int) -> torch.Tensor:
    """`encode_image` on the same token grid `dense` uses (stride may overlap patches)."""
    with torch.inference_mode():
        hidden = model.embed_tokens(model.preprocess(frames), stride).tokens
        for layer in model.layers:
            hidden = run_layer(layer, hidden)
        return model.head(hidden)


def case_runner(
    model: VisionLanguageModel, frames: torch.Tensor, stride: int, case: str
) -> Callable[[], Any]:
    depth = len(model.layers)
    runners: dict[str, Callable[[], Any]] = {
        "plain": lambda: plain_forward(model, frames, stride),
        "masked_L": lambda: dense(model, frames, stride=stride),
        "masked_Lm1": lambda: dense(model, frames, stride=stride, layer=depth - 1, max_batch=MAX_BATCH),
        "naive_L": lambda: dense_reference(model, frames, stride=stride),
    }
    return runners[case]


def interleaved_medians(
    runners: dict[str, Callable[[], Any]], repeats: int, sync: Callable[[], None]
) -> dict[str, float]:
    """Median seconds per case, the cases interleaved (A B C A B C ...) so load drift on a shared
    machine hits them alike and their ratios stay meaningful."""
    for run in runners.values():  # warm-up: allocator, kernels, lazily built tables
        run()
    sync()
    times: dict[str, list[float]] = {case: [] for case in runners}
    for _ in range(repeats):
        for case, run in runners.items():
            started = time.perf_counter()
            run()
            sync()
            times[case].append(time.perf_counter() - started)
    return {case: statistics.median(values) for case, values in times.items()}


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def measure_peak_mb(args: argparse.Namespace, frame: tuple[int, int], stride: int, case: str) -> float | None:
    """Peak RSS growth (MiB) of one call of `case`, in a fresh process (CPU only)."""
    if args.device != "cpu" or not Path("/proc/self/clear_refs").exists():
        return None
    job = json.dumps(
        {"model": args.model, "frame": frame, "stride": stride, "case": case, "threads": args.threads}
    )
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}
    done = subprocess.run(
        [sys.executable, "-m", "bench.features", "--memory-worker", job],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(json.loads(done.stdout.strip().splitlines()[-1])["peak_mb"])


def memory_worker(job: dict[str, Any]) -> None:
    torch.set_num_threads(job["threads"])
    model = load_model(job["model"])
    frames = torch.rand(1, 3, *job["frame"], generator=torch.Generator().manual_seed(0))
    run = case_runner(model, frames, job["stride"], job["case"])
    run()  # warm-up, then measure from the settled resident set
    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # reset the high-water mark to the current RSS
    baseline = _status_kb("VmRSS")
    run()
    print(json.dumps({"peak_mb": (_status_kb("VmHWM") - baseline) / 1024}))


def machine_info(device: str) -> dict[str, Any]:
    info = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "device": device,
        "load_average": list(os.getloadavg()),
    }
    if device.startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def run_setup(
    args: argparse.Namespace, model: VisionLanguageModel, frame: tuple[int, int], stride: int
) -> dict[str, Any]:
    frames = torch.rand(1, 3, *frame, generator=torch.Generator().manual_seed(0))
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    grid = dense(model, frames, stride=stride).grid
    runners = {case: case_runner(model, frames, stride, case) for case in CASES}
    seconds = interleaved_medians(runners, args.repeats, sync)
    if not args.skip_naive:  # N full forwards in one call: the first few warm it up, one run suffices
        started = time.perf_counter()
        case_runner(model, frames, stride, "naive_L")()
        sync()
        seconds["naive_L"] = time.perf_counter() - started
    peaks = {case: measure_peak_mb(args, frame, stride, case) for case in CASES} if args.memory else {}
    row: dict[str, Any] = {
        "frame": list(frame),
        "stride": stride,
        "grid": list(grid),
        "targets": grid[0] * grid[1],
        "tokens": 1 + grid[0] * grid[1] if model.num_prefix else grid[0] * grid[1],
        "seconds": seconds,
        "masked_over_plain": seconds["masked_L"] / seconds["plain"],
        "masked_Lm1_over_plain": seconds["masked_Lm1"] / seconds["plain"],
        "masked_Lm1_max_batch": MAX_BATCH,
        "peak_mb": peaks,
    }
    if "naive_L" in seconds:
        row["naive_over_masked"] = seconds["naive_L"] / seconds["masked_L"]
        row["naive_over_masked_Lm1"] = seconds["naive_L"] / seconds["masked_Lm1"]
    return row


def print_table(result: dict[str, Any]) -> None:
    header = (
        f"{'frame':>9} {'str':>3} {'grid':>6} {'plain s':>8} {'mask L s':>8} {'ratio':>6} "
        f"{'naive s':>8} {'speedup':>8} {'mask L-1 s':>10} {'peak MiB plain/L/L-1':>22}"
    )
    print(
        f"dense features, {result['model']} on {result['machine']['cpu']} ({result['machine']['device']}), "
        f"{result['machine']['torch_threads']} thread(s), torch {result['machine']['torch']}, "
        f"medians of {result['repeats']}"
    )
    print(header)
    for row in result["rows"]:
        s = row["seconds"]
        peaks = "/".join("-" if row["peak_mb"].get(c) is None else f"{row['peak_mb'][c]:.0f}" for c in CASES)
        naive = f"{s['naive_L']:8.2f}" if "naive_L" in s else f"{'-':>8}"
        speedup = f"{row['naive_over_masked']:7.1f}x" if "naive_over_masked" in row else f"{'-':>8}"
        frame, grid = "x".join(map(str, row["frame"])), "x".join(map(str, row["grid"]))
        print(
            f"{frame:>9} {row['stride']:>3} {grid:>6} "
            f"{s['plain']:8.3f} {s['masked_L']:8.3f} {row['masked_over_plain']:6.2f} {naive} {speedup} "
            f"{s['masked_Lm1']:10.3f} {peaks:>22}"
        )
    print(
        f"targets: masked/plain <= {TARGET_RATIO} -> {result['meets_targets']['masked_over_plain']}; "
        f"naive/masked >= {TARGET_SPEEDUP} -> {result['meets_targets']['naive_over_masked']}"
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="random:clip-b16")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--skip-naive", action="store_true", help="skip the slow per-patch reference")
    parser.add_argument("--no-memory", dest="memory", action="store_false", help="skip peak-memory workers")
    parser.add_argument("--output", type=Path, default=RESULTS / "features.json")
    parser.add_argument("--memory-worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_worker:
        memory_worker(json.loads(args.memory_worker))
        return {}
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    model = load_model(args.model, device=args.device)
    rows = [run_setup(args, model, frame, stride) for frame, stride in SETUPS]
    result = {
        "bench": "features",
        "model": args.model,
        "machine": machine_info(args.device),
        "repeats": args.repeats,
        "note": "wall-clock medians on a CPU shared with other jobs; naive timed once (N forwards)",
        "rows": rows,
        "targets": {"masked_over_plain_max": TARGET_RATIO, "naive_over_masked_min": TARGET_SPEEDUP},
        "meets_targets": {
            "masked_over_plain": all(row["masked_over_plain"] <= TARGET_RATIO for row in rows),
            "naive_over_masked": None
            if args.skip_naive
            else all(row["naive_over_masked"] >= TARGET_SPEEDUP for row in rows),
        },
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    return result


if __name__ == "__main__":
    main()
