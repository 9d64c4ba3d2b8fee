"""`dalab demo` (`make demo`): the product end to end on one machine, in one command.

It starts `dalab serve` on a free loopback port with the embedded defaults (SQLite in a temporary
data directory, local worker processes, the rule-based LLM stub, the built-in model and the shipped
policy), queues a small `debug` campaign on DriveWorld through the Python client, shows progress,
prints the result table, writes `demo_report/report.md` (results, ranked concepts, the campaign's
plots, a per-patch concept map of one frame, a few service metrics) and stops the server.

The defaults are sized to finish well inside 10 minutes on 2 CPU cores; `--trials`, `--horizon`,
`--n-concepts` trade time for less noisy numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from service.client import Client

# Variables that would point the demo's server away from its own embedded, throwaway setup.
_NOT_INHERITED = ("DA_DATABASE_URL", "DA_BOOTSTRAP_KEY_FILE", "DA_EXECUTOR", "DA_HOST", "DA_PORT", "DA_URL")
_REPORTED_METRICS = (
    "dalab_jobs{",
    "dalab_job_duration_seconds_sum",
    "dalab_job_duration_seconds_count",
    "dalab_job_attempts_total",  # counted in the worker processes, added up by the server's /metrics
    "dalab_llm_cache_lookups_total",
    "dalab_llm_requests_total",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo_report"), help="report folder")
    parser.add_argument("--data-dir", type=Path, help="server data directory (default: a temporary one)")
    parser.add_argument("--model", help="model id (default: the server's DA_MODEL_ID, the built-in mini)")
    parser.add_argument("--policy", help="policy name (default: the server's DA_POLICY, the shipped ours)")
    parser.add_argument("--scenario", help="scenario code or paper row label (default: the ID scenario)")
    parser.add_argument("--concepts", help="comma-separated source concepts (default: ask the LLM stub)")
    parser.add_argument("--n-concepts", type=int, default=3, help="concepts asked of the LLM (2^n subsets)")
    parser.add_argument("--trials", type=int, default=3, help="closed-loop trials per subset job")
    parser.add_argument("--horizon", type=float, default=10.0, help="seconds per trial")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes")
    parser.add_argument("--timeout", type=float, default=480.0, help="give up on the campaign after this")
    parser.add_argument("--frame", type=Path, help="PNG for the concept map (default: a DriveWorld frame)")
    parser.add_argument(
        "--no-filter-unmatched", action="store_true", help="keep concepts never matched on sample frames"
    )


def run_demo(args: argparse.Namespace) -> int:
    _check_arguments(args)
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = {k: v for k, v in {"DA_MODEL_ID": args.model, "DA_POLICY": args.policy}.items() if v}
    with (
        _data_dir(args.data_dir) as data_dir,
        LocalServer.start(data_dir, args.out / "server.log", workers=args.workers, env=overrides) as server,
    ):
        print(f"dalab demo: server {server.url} (data in {data_dir}, log in {server.log_path})", flush=True)
        with Client(server.url, server.api_key, timeout_s=120) as lab:
            return _campaign_and_report(lab, args, server)


def _check_arguments(args: argparse.Namespace) -> None:
    for name in ("n_concepts", "trials", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}: must be at least 1, got {getattr(args, name)}")
    for name in ("horizon", "timeout"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name}: must be positive seconds, got {getattr(args, name)}")
    if args.frame is not None and not args.frame.is_file():
        raise ValueError(f"--frame: {args.frame} is not a file; pass a PNG or JPEG frame, or leave it out")


@contextlib.contextmanager
def _data_dir(chosen: Path | None) -> Iterator[Path]:
    if chosen is not None:
        chosen.mkdir(parents=True, exist_ok=True)
        yield chosen
        return
    with tempfile.TemporaryDirectory(prefix="dalab-demo-") as tmp:
        yield Path(tmp)


@dataclass
class LocalServer:
    """`dalab serve` in a child process on a free loopback port, its log in a file."""

    process: subprocess.Popen[bytes]
    url: str
    api_key: str
    log_path: Path

    @classmethod
    @contextlib.contextmanager
    def start(
        cls,
        data_dir: Path,
        log_path: Path,
        *,
        executor: str = "local",
        workers: int = 2,
        env: dict[str, str] | None = None,
        startup_s: float = 180.0,
    ) -> Iterator[LocalServer]:
        """Serve with the embedded defaults in `data_dir`; `env` adds DA_* settings. Stops on exit."""
        port = _free_port()
        child_env = {k: v for k, v in os.environ.items() if k not in _NOT_INHERITED}
        child_env.update(DA_DATA_DIR=str(data_dir), HF_HUB_OFFLINE=child_env.get("HF_HUB_OFFLINE", "1"))
        child_env.update(env or {})
        command = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
        command += ["--executor", executor, "--workers", str(workers)]
        with open(log_path, "wb") as log_file:
            process = subprocess.Popen(command, env=child_env, stdout=log_file, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}"
        try:
            _wait_healthy(process, url, log_path, startup_s)
            key = (data_dir / "admin.key").read_text().strip()
            yield cls(process, url, key, log_path)
        finally:
            _stop(process)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait_healthy(process: subprocess.Popen[bytes], url: str, log_path: Path, startup_s: float) -> None:
    deadline = time.monotonic() + startup_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited with {process.returncode}:\n{_tail(log_path)}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{url}/v1/health", timeout=2).status_code == 200:
                return
        time.sleep(0.3)
    raise TimeoutError(f"the server did not answer /v1/health within {startup_s:.0f} s:\n{_tail(log_path)}")


def _stop(process: subprocess.Popen[bytes]) -> None:
    """SIGINT first: uvicorn shuts down cleanly and the lifespan stops the worker processes."""
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGINT)
    try:
        process.wait(60)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)


def _tail(path: Path, lines: int = 30) -> str:
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


# --- the campaign and its report ---------------------------------------------------------------------


def _campaign_and_report(lab: Client, args: argparse.Namespace, server: LocalServer) -> int:
    health = lab.health()
    print(f"dalab demo: version {health['version']} on {health['database']}, executor {health['executor']}")
    request: dict[str, Any] = {
        "kind": "debug",
        "name": "demo",
        "trials": args.trials,
        "horizon_s": args.horizon,
        "n_concepts": args.n_concepts,
        "filter_unmatched": not args.no_filter_unmatched,
    }
    optional = {"model": args.model, "policy": args.policy, "scenario": args.scenario}
    request.update({k: v for k, v in optional.items() if v is not None})
    if args.concepts:
        request["concepts"] = [c.strip() for c in args.concepts.split(",") if c.strip()]
    started = time.monotonic()
    campaign = lab.create_campaign(**request)
    print(f"dalab demo: campaign {campaign.id} queued ({lab.base_url}{campaign.links['self']})", flush=True)
    try:
        done = lab.wait(campaign.id, progress=True, timeout_s=args.timeout, raise_on_failure=False)
    except TimeoutError:
        print(f"dalab demo: still running after {args.timeout:.0f} s; cancelling", file=sys.stderr)
        lab.cancel(campaign.id)
        done = lab.wait(campaign.id, progress=False, timeout_s=60, raise_on_failure=False)
    elapsed = time.monotonic() - started
    rows = lab.result_rows(campaign.id)
    print()
    print(result_table(rows))
    summary = lab.summary(campaign.id) if done.status == "succeeded" else {}
    for item in summary.get("ranked_concepts", []):
        effect = item["marginal_effect"]
        print(f"  {item['concept']:<24} marginal effect {'-' if effect is None else f'{effect:+.3f}'}")
    report = write_report(lab, args, done, rows, summary, elapsed, server.url)
    print(f"\ndalab demo: campaign {done.status} in {elapsed:.0f} s; report {report}")
    if done.status != "succeeded":
        print(f"dalab demo: {done.error}", file=sys.stderr)
        return 1
    return 0


def _table_columns(rows: Sequence[dict[str, str]]) -> list[str]:
    failures = sorted(k for k in (rows[0] if rows else {}) if k.startswith("failures_"))
    return ["label", "soft_success", "trials", *failures]


def _best_first(rows: Sequence[dict[str, str]]) -> list[dict[str, str]]:
    return sorted(rows, key=lambda r: -float(r["soft_success"] or -1))


def result_table(rows: Sequence[dict[str, str]]) -> str:
    """Rows of the results CSV as an aligned text table, best soft success first."""
    if not rows:
        return "(no results)"
    header = _table_columns(rows)
    body = [[_cell(r.get(c), markdown=False) for c in header] for r in _best_first(rows)]
    widths = [max(len(h), *(len(row[i]) for row in body)) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in body]
    return "\n".join(lines)


def _markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _cell(value: Any, *, markdown: bool = True) -> str:
    """Blank -> '-', fractions (floats, or CSV text holding one) -> 3 decimals."""
    if value is None or value == "":
        return "-"
    if isinstance(value, str) and "." in value:
        with contextlib.suppress(ValueError):
            value = float(value)
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value).replace("|", "\\|") if markdown else str(value)


def write_report(
    lab: Client,
    args: argparse.Namespace,
    campaign: Any,
    rows: Sequence[dict[str, str]],
    summary: dict[str, Any],
    elapsed_s: float,
    url: str,
) -> Path:
    out: Path = args.out
    (out / "results.csv").write_text(lab.results_csv(campaign.id))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    md = [
        "# Drive Anywhere Lab: demo report",
        "",
        f"Campaign {campaign.id} (`debug`): **{campaign.status}** in {elapsed_s:.0f} s, "
        f"{campaign.progress.succeeded}/{campaign.progress.total} jobs succeeded. "
        f"Model `{campaign.model}`, policy `{campaign.policy}`, "
        f"scenario `{campaign.request.get('scenario') or 'ID'}`, {args.trials} trials of {args.horizon:g} s.",
        "",
    ]
    if campaign.error:
        md += [f"Error: `{campaign.error}`", ""]
    md += ["## Concepts", ""]
    for concept_set in lab.concept_sets(campaign.id):
        origin = concept_set.provenance.get("origin", "request")
        md.append(f"- {concept_set.role} ({origin}): {', '.join(concept_set.concepts) or '-'}")
        md += [f"  - removed `{r['concept']}`: {r['reason']}" for r in concept_set.removed]
    md += ["", "## Results", "", "Soft success when the policy sees the scene only through each subset.", ""]
    md += [_markdown_table(_best_first(rows), _table_columns(rows)), ""]
    if summary.get("ranked_concepts"):
        md += [
            "## Concepts ranked by marginal effect",
            "",
            _markdown_table(summary["ranked_concepts"], ["concept", "marginal_effect"]),
            "",
        ]
    plots = [a for a in lab.artifacts(campaign.id) if a.media_type == "image/png"]
    if plots:
        md += ["## Plots", ""]
    for artifact in plots:
        (out / artifact.name).write_bytes(lab.artifact_bytes(artifact.id))
        md += [f"![{artifact.name}]({artifact.name})", ""]
    concepts = _map_concepts(lab, campaign.id)
    md += _concept_map_section(lab, args, campaign, concepts)
    md += ["## Service metrics (from /metrics)", "", "```"]
    scrape = httpx.get(f"{url}/metrics", timeout=10).text
    md += [line for line in scrape.splitlines() if line.startswith(_REPORTED_METRICS)]
    md += ["```", "", "Rerun with `dalab demo`; the flags are in `dalab demo --help`.", ""]
    report = out / "report.md"
    report.write_text("\n".join(md))
    return report


def _map_concepts(lab: Client, campaign_id: int) -> list[str]:
    sources = [s for s in lab.concept_sets(campaign_id) if s.role == "source"]
    return list(sources[0].concepts) if sources and sources[0].concepts else ["road", "car", "tree", "sky"]


def _concept_map_section(
    lab: Client, args: argparse.Namespace, campaign: Any, concepts: list[str]
) -> list[str]:
    frame = (
        args.frame.read_bytes()
        if args.frame is not None
        else _driveworld_frame(campaign.request.get("scenario"))
    )
    (args.out / "frame.png").write_bytes(frame)
    model = campaign.model
    picture = lab.match([frame], concepts, model=model, png=True)
    (args.out / "concept_map.png").write_bytes(picture)  # type: ignore[arg-type]
    answer = lab.match([frame], concepts, model=model)
    labels = answer.frames[0]["labels"]  # type: ignore[union-attr]
    total = sum(len(row) for row in labels) or 1
    counts = [
        {
            "concept": c,
            "patches": sum(row.count(i) for row in labels),
            "share": sum(row.count(i) for row in labels) / total,
        }
        for i, c in enumerate(answer.concepts)  # type: ignore[union-attr]
    ]
    counts.sort(key=lambda item: -item["patches"])
    return [
        "## Per-patch concept map of one frame",
        "",
        f"Each patch of the frame labelled with its best-matching concept (`POST /v1/concepts/match`, "
        f"model `{model}`, grid {answer.grid[0]}x{answer.grid[1]}).",  # type: ignore[union-attr]
        "",
        "![frame](frame.png) ![concept map](concept_map.png)",
        "",
        _markdown_table(counts, ["concept", "patches", "share"]),
        "",
    ]


def _driveworld_frame(scenario_code: str | None) -> bytes:
    """The first camera frame of a DriveWorld rollout of the campaign's scenario, as PNG."""
    from PIL import Image

    from service import engine

    frames = engine.sample_frames(engine.scenario(scenario_code), 1)
    buffer = io.BytesIO()
    Image.fromarray(frames[0]).save(buffer, format="PNG")
    return buffer.getvalue()
