"""`dalab`: serve the API, run workers, and drive campaigns from a shell.

dalab serve                          # API on 127.0.0.1:8000, SQLite + local workers + rule-based LLM
dalab worker --workers 4             # more workers on the same database (this or another machine)
dalab worker --executor ray          # a Ray driver: jobs run on actors of DA_RAY_ADDRESS (or a local Ray)
dalab demo                           # the whole product once: serve, a debug campaign, a report, stop
dalab campaign create --kind debug --concepts car,road,tree,sky --wait
dalab campaign results 1 --csv > results.csv
dalab concepts match frame.png car road tree
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from service.settings import Settings


def _settings(args: argparse.Namespace) -> Settings:
    overrides = {
        k: v
        for k, v in {
            "host": getattr(args, "host", None),
            "port": getattr(args, "port", None),
            "workers": getattr(args, "workers", None),
            "executor": getattr(args, "executor", None),
        }.items()
        if v is not None
    }
    return Settings(**overrides)


def _share_process_metrics(settings: Settings) -> None:
    """Turn on prometheus_client's multiprocess mode in a fresh folder before anything imports it, so
    the server's /metrics adds up its own counters and those of its worker processes and local Ray
    actors (they inherit the variable). One server per data directory: the folder is emptied here."""
    import shutil

    if os.environ.get("PROMETHEUS_MULTIPROC_DIR") or "prometheus_client" in sys.modules:
        return  # the operator chose a folder, or it is too late for this process
    path = settings.data_dir / "prometheus"
    shutil.rmtree(path, ignore_errors=True)  # a previous run's files would add to this run's counters
    path.mkdir(parents=True)
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(path)


def cmd_serve(args: argparse.Namespace) -> int:
    settings = _settings(args)
    _share_process_metrics(settings)
    import uvicorn

    from service.app import create_app
    from service.observability import configure_logging

    configure_logging(settings)
    # JSON logs: uvicorn's own loggers propagate to the JSON root handler instead of its text config.
    log_config = None if settings.log_format == "json" else uvicorn.config.LOGGING_CONFIG
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=log_config,
    )
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from service.app import initialise_database
    from service.db.session import Database
    from service.jobs.executors import Executor, LocalExecutor
    from service.jobs.worker import Worker
    from service.observability import configure_logging

    settings = _settings(args)
    configure_logging(settings)
    db = Database(settings.resolved_database_url)
    secret = initialise_database(settings, db)
    if secret is not None:
        print(f"dalab: created the bootstrap admin API key (also in {settings.resolved_key_file}):\n{secret}")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if settings.executor != "ray" and settings.workers == 1:  # in this process: one pid, nothing orphaned
        Worker(settings, db, stop_event=stop).run_forever()
        db.dispose()
        return 0
    if settings.executor == "ray":
        from service.jobs.ray_executor import RayExecutor

        executor: Executor = RayExecutor(settings, db)
    else:
        executor = LocalExecutor(settings)
    executor.start()
    stop.wait()
    executor.stop()
    db.dispose()
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from service.demo import run_demo

    return run_demo(args)


def _client(args: argparse.Namespace) -> Any:
    from service.client import Client

    return Client(args.url, args.api_key)


def _print(value: Any) -> None:
    data = value.model_dump(mode="json") if hasattr(value, "model_dump") else value
    print(json.dumps(data, indent=2, default=str))


def _print_answer(args: argparse.Namespace, ask: Callable[[Any], Any]) -> int:
    """One client call whose answer is printed as JSON (the commands that only show what the API says)."""
    with _client(args) as lab:
        _print(ask(lab))
    return 0


def _csv_list(text: str | None) -> list[str] | None:
    return None if text is None else [part.strip() for part in text.split(",") if part.strip()]


def cmd_campaign_create(args: argparse.Namespace) -> int:
    request: dict[str, Any] = {
        "kind": args.kind,
        "trials": args.trials,
        "horizon_s": args.horizon,
        "seed": args.seed,
        "n_concepts": args.n_concepts,
    }
    optional = {
        "name": args.name,
        "scenario": args.scenario,
        "model": args.model,
        "policy": args.policy,
        "budget": args.budget,
        "concepts": _csv_list(args.concepts),
        "targets": _csv_list(args.targets),
        "scenarios": _csv_list(args.scenarios),
    }
    request.update({k: v for k, v in optional.items() if v is not None})
    if args.swap:
        pairs = [item.split("=", 1) for item in args.swap]
        if any(len(p) != 2 for p in pairs):
            raise SystemExit("--swap: use SOURCE=TARGET, e.g. --swap car=deer")
        request["swap"] = dict(pairs)  # type: ignore[arg-type]
    if args.thresholds:
        request["thresholds"] = [
            None if t in ("null", "none") else float(t) for t in args.thresholds.split(",")
        ]
    if args.no_filter_unmatched:
        request["filter_unmatched"] = False
    with _client(args) as lab:
        if args.dry_run:
            _print(lab.plan_campaign(**request))
            return 0
        campaign = lab.create_campaign(idempotency_key=args.idempotency_key, **request)
        print(f"campaign {campaign.id} queued: {lab.base_url}{campaign.links['self']}", file=sys.stderr)
        if args.wait:
            campaign = lab.wait(campaign.id, raise_on_failure=False)
        _print(campaign)
        return 1 if campaign.status == "failed" else 0


def cmd_campaign_status(args: argparse.Namespace) -> int:
    return _print_answer(args, lambda lab: lab.campaign(args.id))


def cmd_campaign_list(args: argparse.Namespace) -> int:
    with _client(args) as lab:
        for c in lab.campaigns(status=args.status):
            done = f"{c.progress.finished}/{c.progress.total}"
            print(f"{c.id:>5}  {c.kind:<14} {c.status:<10} {done:>9}  {c.name}")
    return 0


def cmd_campaign_wait(args: argparse.Namespace) -> int:
    with _client(args) as lab:
        campaign = lab.wait(args.id, raise_on_failure=False, timeout_s=args.timeout)
        _print(campaign)
        if campaign.status == "succeeded":
            _print(lab.summary(args.id))
    return 1 if campaign.status == "failed" else 0


def cmd_campaign_results(args: argparse.Namespace) -> int:
    with _client(args) as lab:
        if args.csv:
            sys.stdout.write(lab.results_csv(args.id))
        else:
            for row in lab.result_rows(args.id):
                print(f"{row['soft_success'] or '-':>8}  {row['label']}")
    return 0


def cmd_campaign_cancel(args: argparse.Namespace) -> int:
    return _print_answer(args, lambda lab: lab.cancel(args.id))


def cmd_campaign_resume(args: argparse.Namespace) -> int:
    return _print_answer(args, lambda lab: lab.resume(args.id, retry_failed=args.retry_failed))


def cmd_concepts_match(args: argparse.Namespace) -> int:
    with _client(args) as lab:
        if args.png:
            data = lab.match([args.image], args.words, model=args.model, png=True)
            with open(args.png, "wb") as fh:
                fh.write(data)  # type: ignore[arg-type]
            print(f"wrote {args.png}", file=sys.stderr)
            return 0
        answer = lab.match([args.image], args.words, model=args.model)
        labels = answer.frames[0]["labels"]
        counts = {word: sum(row.count(i) for row in labels) for i, word in enumerate(answer.concepts)}
        total = sum(counts.values()) or 1
        for word, n in sorted(counts.items(), key=lambda kv: -kv[1]):
            print(f"{word:<24} {n:>5} patches  {100 * n / total:5.1f} %")
    return 0


def cmd_keys_create(args: argparse.Namespace) -> int:
    return _print_answer(args, lambda lab: lab.create_key(args.name, _csv_list(args.scopes) or []))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dalab", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="start the API server (migrates the database first)")
    serve.add_argument("--host", help="bind address (default DA_HOST or 127.0.0.1)")
    serve.add_argument("--port", type=int)
    serve.add_argument("--workers", type=int, help="local worker processes")
    serve.add_argument("--executor", choices=["inline", "local", "ray", "none"])
    serve.set_defaults(func=cmd_serve)

    worker = sub.add_parser("worker", help="run job workers against DA_DATABASE_URL")
    worker.add_argument(
        "--workers", type=int, help="processes (1 runs in this process); ray: CPUs of a local Ray"
    )
    worker.add_argument(
        "--executor", choices=["local", "ray"], help="local processes (default) or a Ray driver (DA_RAY_*)"
    )
    worker.set_defaults(func=cmd_worker)

    demo = sub.add_parser("demo", help="serve on loopback, run a small debug campaign, write a report, stop")
    from service.demo import add_arguments as add_demo_arguments

    add_demo_arguments(demo)
    demo.set_defaults(func=cmd_demo)

    def client_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--url", default=None, help="API root (default DA_URL or http://127.0.0.1:8000)")
        p.add_argument("--api-key", default=None, help="default DA_API_KEY or the local admin.key file")

    campaign = sub.add_parser("campaign", help="create and follow campaigns").add_subparsers(
        dest="action", required=True
    )
    create = campaign.add_parser("create", help="queue a campaign")
    client_args(create)
    create.add_argument(
        "--kind", required=True, choices=["debug", "augment", "cross_modal", "probe", "counterfactual"]
    )
    create.add_argument("--name")
    create.add_argument("--scenario", help="scenario code or paper row label (default: ID)")
    create.add_argument(
        "--scenarios", help="comma-separated scenario codes (augment, counterfactual, cross_modal)"
    )
    create.add_argument("--model")
    create.add_argument("--policy")
    create.add_argument("--concepts", help="comma-separated source concepts (default: ask the LLM)")
    create.add_argument("--targets", help="comma-separated target concepts (augment)")
    create.add_argument("--swap", action="append", help="SOURCE=TARGET (counterfactual), repeatable")
    create.add_argument(
        "--thresholds", help="comma-separated thresholds, 'null' or 'inf' allowed (cross_modal)"
    )
    create.add_argument("--trials", type=int, default=10)
    create.add_argument("--horizon", type=float, default=20.0, help="seconds per trial")
    create.add_argument("--seed", type=int, default=0)
    create.add_argument("--n-concepts", type=int, default=6)
    create.add_argument("--budget", type=int, help="most subset jobs when not exhaustive")
    create.add_argument(
        "--no-filter-unmatched", action="store_true", help="keep concepts never matched on sample frames"
    )
    create.add_argument("--dry-run", action="store_true", help="print the plan; queue nothing")
    create.add_argument("--wait", action="store_true", help="follow progress until the campaign finishes")
    create.add_argument("--idempotency-key")
    create.set_defaults(func=cmd_campaign_create)

    for name, func, help_text in (
        ("status", cmd_campaign_status, "show one campaign"),
        ("wait", cmd_campaign_wait, "follow a campaign, then print its summary"),
        ("results", cmd_campaign_results, "print a campaign's results"),
        ("cancel", cmd_campaign_cancel, "cancel a campaign"),
        ("resume", cmd_campaign_resume, "re-queue a cancelled campaign's jobs"),
    ):
        p = campaign.add_parser(name, help=help_text)
        client_args(p)
        p.add_argument("id", type=int)
        p.set_defaults(func=func)
        if name == "results":
            p.add_argument("--csv", action="store_true", help="CSV on stdout")
        if name == "wait":
            p.add_argument("--timeout", type=float, default=None, help="give up after this many seconds")
        if name == "resume":
            p.add_argument("--retry-failed", action="store_true", help="re-queue failed jobs too")
    listing = campaign.add_parser("list", help="list campaigns")
    client_args(listing)
    listing.add_argument("--status")
    listing.set_defaults(func=cmd_campaign_list)

    concepts = sub.add_parser("concepts", help="concept queries").add_subparsers(dest="action", required=True)
    match = concepts.add_parser("match", help="which concept each patch of IMAGE matches best")
    client_args(match)
    match.add_argument("image")
    match.add_argument("words", nargs="+")
    match.add_argument("--model")
    match.add_argument("--png", help="write the concept map picture here instead")
    match.set_defaults(func=cmd_concepts_match)

    keys = sub.add_parser("keys", help="API keys (admin)").add_subparsers(dest="action", required=True)
    key_create = keys.add_parser("create", help="create a key; prints its secret once")
    client_args(key_create)
    key_create.add_argument("name")
    key_create.add_argument("--scopes", default="read", help="comma-separated: read, write, admin")
    key_create.set_defaults(func=cmd_keys_create)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from service.client import ApiError

    try:
        return int(args.func(args) or 0)
    except ApiError as exc:
        print(f"dalab: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
