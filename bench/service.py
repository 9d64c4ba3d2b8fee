"""Service overheads: queue claim+complete per job, planning a 1000-job campaign, GET latency under
concurrency, and the API server's peak RSS with the `mini` model loaded.

    python -m bench.service [--jobs 500] [--clients 20] [--requests 50] [--postgres URL] [--model mini]

- `claim+complete`: ms per job for one worker draining N queued jobs (claim, then complete with a
  result row), on SQLite (WAL file) and on PostgreSQL (a scratch schema; from --postgres or
  DA_TEST_POSTGRES_URL). Target <= 10 ms/job.
- `plan 1000 jobs`: a `debug` campaign over 12 concepts with budget 999 (+ image features = 1000
  evaluation jobs): concept filtering, the budgeted subset design, transform configs, keys, and the
  bulk insert. The model is loaded before timing (`random:clip-tiny`). Target <= 2 s.
- `GET p50/p99`: a `dalab serve` subprocess (SQLite, no executor) answering GET /v1/campaigns/{id}
  from `--clients` concurrent loopback clients. Target p99 <= 50 ms. The clients are keep-alive
  connections of one asyncio event loop in this process with a minimal HTTP/1.1 client (like wrk:
  the load generator must cost little beside the server, or on two cores it measures itself); the
  same GETs from as many httpx clients in threads (what a user's script runs, 1.6 ms of CPU per
  call here, more than the server's) are reported beside it. Also the server's and the load
  generator's CPU time per GET and the load average: with 20 clients in flight the latency is mostly
  queueing for a CPU, so on a shared machine it moves with the load while the CPU per GET does not.
  This process's heap holds the model of the planning measurement; it is frozen for the GETs, so a
  full collection of its GC (a few hundred ms, all clients stopped) is not counted as server latency.
- `server peak RSS`: VmHWM of that server after it loaded `--model` through /v1/concepts/encode.
  Target <= 1.5 GB.

Writes `bench/results/service.json`.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from bench.machine import cpu_model
from service.db.models import Campaign, Job
from service.db.session import Database
from service.jobs.queue import JobOutput, JobQueue
from service.settings import Settings

RESULTS = Path(__file__).resolve().parent / "results"
TARGETS = {"claim_complete_ms": 10.0, "plan_1000_s": 2.0, "get_p99_ms": 50.0, "rss_mb": 1536.0}
PLAN_CONCEPTS = [
    "road",
    "car",
    "tree",
    "sky",
    "dark",
    "lane marking",
    "house",
    "grass",
    "fence",
    "pole",
    "traffic light",
    "building",
]


def machine() -> dict[str, Any]:
    """Where a benchmark ran. The load average says how busy the machine was (it is shared: other work
    inflates every latency and overhead measured on it)."""
    return {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()),
    }


def write_result(path: Path, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")


def queue_overhead(url: str, jobs: int) -> float:
    """Milliseconds per job for claim + complete."""
    db = Database(url)
    db.migrate()
    with db.session() as session:
        campaign = Campaign(kind="debug", status="running", stage=1, model_id="m", policy="p")
        session.add(campaign)
        session.flush()
        session.execute(
            Job.__table__.insert(),
            [
                dict(
                    campaign_id=campaign.id,
                    key=f"{uuid.uuid4().hex}",
                    kind="swap_eval",
                    stage=1,
                    config={"i": i},
                    status="queued",
                    attempt=0,
                    max_attempts=3,
                    priority=0,
                    cancel_requested=False,
                )
                for i in range(jobs)
            ],
        )
        session.commit()
    queue = JobQueue(db, lease_s=60, retry_backoff_s=0)
    started = time.perf_counter()
    done = 0
    while (job := queue.claim("bench")) is not None:
        queue.complete(job, JobOutput(soft_success=0.5, metrics={"trials": 1}))
        done += 1
    elapsed = time.perf_counter() - started
    db.dispose()
    if done != jobs:
        raise RuntimeError(f"drained {done} jobs, expected {jobs}")
    return 1000 * elapsed / jobs


def postgres_scratch(base: str) -> tuple[str, Any]:
    schema = f"dalab_bench_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()

    url = make_url(base).update_query_dict({"options": f"-csearch_path={schema}"})
    return url.render_as_string(hide_password=False), drop


def plan_seconds(workdir: Path, model_id: str) -> tuple[float, int]:
    from service.engine import load_model
    from service.llm import RuleBasedLLM
    from service.orchestrator import Planner, create_campaign, write_plan
    from service.schemas import CampaignCreate

    settings = Settings(
        data_dir=workdir,
        database_url=f"sqlite:///{workdir / 'plan.db'}",
        executor="none",
        max_campaign_jobs=5000,
    )
    db = Database(settings.resolved_database_url)
    db.migrate()
    model = load_model(model_id)
    request = CampaignCreate(kind="debug", concepts=PLAN_CONCEPTS, budget=999, filter_unmatched=False)
    model.encode_text(["warm up"])
    started = time.perf_counter()
    plan = Planner(settings, RuleBasedLLM(), model).plan(request, model_id=model_id, policy="ours")
    with db.session() as session:
        campaign = create_campaign(session, request, settings, None)
        write_plan(session, campaign, plan, settings)
        session.commit()
    elapsed = time.perf_counter() - started
    db.dispose()
    return elapsed, sum(job.kind != "summarize" for job in plan.jobs)


def start_server(workdir: Path) -> tuple[subprocess.Popen[bytes], str, str]:
    port_file = workdir / "port"
    env = {
        **os.environ,
        "DA_DATA_DIR": str(workdir / "server"),
        "DA_EXECUTOR": "none",
        "DA_LOG_LEVEL": "warning",
        "DA_PORT": "0",
        "OMP_NUM_THREADS": "1",
        "HF_HUB_OFFLINE": "1",
    }
    code = (
        "import sys, uvicorn; from service.app import create_app; from service.settings import Settings\n"
        "s = Settings(); server = uvicorn.Server(uvicorn.Config(create_app(s), host='127.0.0.1', port=0,"
        " log_level='warning'))\n"
        "import threading, time, pathlib\n"
        "def report():\n"
        "    while not server.started: time.sleep(0.05)\n"
        "    port = server.servers[0].sockets[0].getsockname()[1]\n"
        f"    pathlib.Path({str(port_file)!r}).write_text(str(port))\n"
        "threading.Thread(target=report, daemon=True).start()\n"
        "server.run()\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    deadline = time.monotonic() + 60
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("the benchmark server did not start")
        time.sleep(0.1)
    key = (workdir / "server" / "admin.key").read_text().strip()
    return proc, f"http://127.0.0.1:{port_file.read_text()}", key


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _asyncio_gets(
    host: str, port: int, path: str, key: str, clients: int, requests: int, go: Callable[[], None]
) -> list[float]:
    """``clients`` keep-alive connections in one event loop, each sending its GETs one after another.

    A minimal HTTP/1.1 client (a request is a fixed byte string; a response is its head plus a
    Content-Length body), so each GET costs the measuring side some 0.1 ms of CPU instead of the
    1.6 ms an httpx call in a thread costs: the latency is the server's, not the load generator's.
    """
    request = f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {key}\r\n\r\n".encode()
    opened = [await asyncio.open_connection(host, port) for _ in range(clients)]

    async def get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(request)
        head = await reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = next(
            int(line.split(b":", 1)[1])
            for line in head.split(b"\r\n")
            if line.lower().startswith(b"content-length:")
        )
        body = await reader.readexactly(length)
        if status != 200:
            raise RuntimeError(f"GET {path} answered {status}: {body[:200]!r}")

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> list[float]:
        mine = []
        for _ in range(requests):
            started = time.perf_counter()
            await get(reader, writer)
            mine.append(1000 * (time.perf_counter() - started))
        return mine

    for reader, writer in opened:
        await get(reader, writer)  # connection warm-up, not timed
    go()
    timed = await asyncio.gather(*(client(reader, writer) for reader, writer in opened))
    for _, writer in opened:
        writer.close()
    return [ms for mine in timed for ms in mine]


def _httpx_thread_gets(
    url: str, path: str, key: str, clients: int, requests: int, go: Callable[[], None]
) -> list[float]:
    """``clients`` threads of this process, each with its own httpx client (what a script would use)."""
    latencies: list[float] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients + 1)  # the clients and this thread, which starts the clock

    def client() -> None:
        mine = []
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}) as http:
            http.get(path).raise_for_status()  # connection warm-up, not timed
            barrier.wait()
            for _ in range(requests):
                started = time.perf_counter()
                http.get(path).raise_for_status()
                mine.append(1000 * (time.perf_counter() - started))
        with lock:
            latencies.extend(mine)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    go()
    for t in threads:
        t.join()
    return latencies


def get_latencies(
    url: str, key: str, clients: int, requests: int, server_pid: int, load_generator: str
) -> dict[str, Any]:
    """GET /v1/campaigns/{id} latencies from ``clients`` concurrent clients (``asyncio`` or ``httpx``)."""
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}) as http:
        campaign = http.post(
            "/v1/campaigns", json={"kind": "debug", "concepts": ["road", "car"], "filter_unmatched": False}
        ).json()
    path = f"/v1/campaigns/{campaign['id']}"
    clock: dict[str, Any] = {}

    def go() -> None:  # called once every client is connected and warm
        clock.update(load=list(os.getloadavg()), server=process_cpu_s(server_pid), own=time.process_time())

    gc.collect()
    gc.freeze()
    if load_generator == "asyncio":
        parts = httpx.URL(url)
        latencies = asyncio.run(_asyncio_gets(parts.host, parts.port, path, key, clients, requests, go))
    else:
        latencies = _httpx_thread_gets(url, path, key, clients, requests, go)
    server_ms = 1000 * (process_cpu_s(server_pid) - clock["server"]) / len(latencies)
    client_ms = 1000 * (time.process_time() - clock["own"]) / len(latencies)
    gc.unfreeze()
    return {
        "load_generator": load_generator,
        "clients": clients,
        "requests": len(latencies),
        "p50": statistics.median(latencies),
        "p99": percentile(latencies, 0.99),
        "server_cpu_ms_per_request": server_ms,
        "client_cpu_ms_per_request": client_ms,
        "load_average_at_start": clock["load"],
    }


def server_rss_mb(proc: subprocess.Popen[bytes], url: str, key: str, model_id: str) -> float:
    response = httpx.post(
        f"{url}/v1/concepts/encode",
        json={"texts": ["car"], "model": model_id},
        headers={"Authorization": f"Bearer {key}"},
        timeout=600,
    )
    response.raise_for_status()
    for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("VmHWM is not in /proc/<pid>/status (Linux only)")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m bench.service", description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=500)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--requests", type=int, default=50, help="GETs per client")
    parser.add_argument("--postgres", default=os.environ.get("DA_TEST_POSTGRES_URL"))
    parser.add_argument("--model", default="mini", help="model loaded for the RSS measurement")
    parser.add_argument("--plan-model", default="random:clip-tiny")
    parser.add_argument("--output", type=Path, default=RESULTS / "service.json")
    args = parser.parse_args(argv)

    result: dict[str, Any] = {
        "machine": machine(),
        "targets": TARGETS,
        "config": vars(args) | {"output": str(args.output)},
    }
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        result["claim_complete_ms"] = {
            "sqlite": queue_overhead(f"sqlite:///{workdir / 'queue.db'}", args.jobs)
        }
        if args.postgres:
            url, drop = postgres_scratch(args.postgres)
            try:
                result["claim_complete_ms"]["postgresql"] = queue_overhead(url, args.jobs)
            finally:
                drop()
        seconds, jobs = plan_seconds(workdir, args.plan_model)
        result["plan"] = {"jobs": jobs, "seconds": seconds}
        proc, url, key = start_server(workdir)
        try:
            result["get_ms"] = get_latencies(url, key, args.clients, args.requests, proc.pid, "asyncio")
            result["get_ms_httpx_threads"] = get_latencies(
                url, key, args.clients, args.requests, proc.pid, "httpx"
            )
            try:
                result["server_rss_mb"] = {
                    "model": args.model,
                    "peak": server_rss_mb(proc, url, key, args.model),
                }
            except httpx.HTTPStatusError as exc:
                result["server_rss_mb"] = {"model": args.model, "error": exc.response.text}
        finally:
            proc.terminate()
            proc.wait(30)

    rows = [
        (f"claim+complete {db} (ms/job)", v, TARGETS["claim_complete_ms"])
        for db, v in result["claim_complete_ms"].items()
    ]
    rows += [
        (f"plan {result['plan']['jobs']} jobs (s)", result["plan"]["seconds"], TARGETS["plan_1000_s"]),
        (f"GET p50 @{args.clients} clients (ms)", result["get_ms"]["p50"], None),
        (f"GET p99 @{args.clients} clients (ms)", result["get_ms"]["p99"], TARGETS["get_p99_ms"]),
        ("server CPU per GET (ms)", result["get_ms"]["server_cpu_ms_per_request"], None),
        ("load generator CPU per GET (ms)", result["get_ms"]["client_cpu_ms_per_request"], None),
        (f"httpx threads: GET p50 @{args.clients} (ms)", result["get_ms_httpx_threads"]["p50"], None),
        (f"httpx threads: GET p99 @{args.clients} (ms)", result["get_ms_httpx_threads"]["p99"], None),
        (
            "httpx threads: client CPU per GET (ms)",
            result["get_ms_httpx_threads"]["client_cpu_ms_per_request"],
            None,
        ),
    ]
    if "peak" in result["server_rss_mb"]:
        rows.append(
            (f"server peak RSS, {args.model} (MB)", result["server_rss_mb"]["peak"], TARGETS["rss_mb"])
        )
    print(f"{'measure':<40} {'value':>10} {'target':>10}  ok")
    for name, value, target in rows:
        ok = "" if target is None else ("yes" if value <= target else "NO")
        print(f"{name:<40} {value:>10.2f} {'' if target is None else f'{target:>10.1f}':>10}  {ok}")
    load = ", ".join(f"{x:.2f}" for x in result["get_ms"]["load_average_at_start"])
    print(f"load average when the GETs started: {load} ({os.cpu_count()} CPUs)")
    if "error" in result["server_rss_mb"]:
        print(f"server peak RSS: could not load {args.model}: {result['server_rss_mb']['error']}")
    write_result(args.output, result)
    return result


if __name__ == "__main__":
    main()
