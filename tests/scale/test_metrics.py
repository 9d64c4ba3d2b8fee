"""/metrics scraped from a live server, and the database collector's numbers on hand-made rows."""

from __future__ import annotations

import datetime as dt

import httpx
from conftest import RunningServer
from prometheus_client.parser import text_string_to_metric_families

from service.db.models import Campaign, Job, utcnow
from service.db.session import Database
from service.observability import JOB_BUCKETS, DatabaseCollector

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def parse(text: str) -> Samples:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def scrape(server: RunningServer) -> Samples:
    response = httpx.get(f"{server.url}/metrics")  # no API key: scrapers are not users
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    return parse(response.text)


def test_metrics_are_scraped_from_a_live_server(server: RunningServer) -> None:
    before = scrape(server)
    request = {"kind": "debug", "n_concepts": 2, "trials": 1, "horizon_s": 1.0, "filter_unmatched": False}
    with server.client() as lab:
        first = lab.wait(lab.create_campaign(**request).id, progress=False, timeout_s=120)
        second = lab.wait(lab.create_campaign(**request).id, progress=False, timeout_s=120)
        assert first.status == second.status == "succeeded"
        assert httpx.get(f"{server.url}/no/such/path").status_code == 404
        swap_jobs = first.progress.total + second.progress.total
        ran = first.progress.total  # the second campaign reuses every result by job key: nothing runs
    after = scrape(server)

    def delta(name: str, **labels: str) -> float:
        return value(after, name, **labels) - value(before, name, **labels)

    # Cluster metrics from the database (this server's own database: absolute values).
    assert value(after, "dalab_jobs", kind="swap_eval", state="succeeded") == swap_jobs
    assert value(after, "dalab_jobs", kind="plan", state="succeeded") == 2
    assert value(after, "dalab_campaigns", state="succeeded") == 2
    assert value(after, "dalab_queue_depth", state="ready") == 0
    assert value(after, "dalab_jobs_lease_expired") == 0
    count = value(after, "dalab_job_duration_seconds_count", kind="swap_eval", state="succeeded")
    inf = value(after, "dalab_job_duration_seconds_bucket", kind="swap_eval", state="succeeded", le="+Inf")
    assert count == inf == ran
    assert value(after, "dalab_job_duration_seconds_sum", kind="swap_eval", state="succeeded") > 0
    # Process metrics (shared by every server of this test process: deltas).
    posted = delta(
        "dalab_http_request_duration_seconds_count", method="POST", route="/v1/campaigns", status="202"
    )
    assert posted == 2
    assert (
        delta("dalab_http_request_duration_seconds_count", method="GET", route="unmatched", status="404") == 1
    )
    # The same planning question twice: the first asks the (stub) LLM, the second is a cache hit.
    assert delta("dalab_llm_cache_lookups_total", result="miss") == 1
    assert delta("dalab_llm_cache_lookups_total", result="hit") == 1
    assert sum(v for (n, _), v in after.items() if n == "dalab_llm_requests_total") >= 1
    assert delta("dalab_job_attempts_total", kind="swap_eval", outcome="succeeded") == ran


def _job(campaign_id: int, n: int, status: str, *, run_s: float | None, delayed: bool = False) -> Job:
    now = utcnow()
    started = None if run_s is None else now - dt.timedelta(seconds=run_s)
    return Job(
        campaign_id=campaign_id,
        key=f"{n:064d}",
        kind="swap_eval",
        stage=1,
        status=status,
        config={},
        started_at=started,
        finished_at=now if run_s is not None and status != "running" else None,
        available_at=now + dt.timedelta(hours=1) if delayed else now - dt.timedelta(seconds=1),
        lease_expires_at=now - dt.timedelta(seconds=5) if status == "running" else None,
    )


def test_database_collector_counts_states_depth_and_durations(db: Database) -> None:
    with db.session() as session:
        campaign = Campaign(kind="debug", status="running", stage=1, model_id="m", policy="p")
        session.add(campaign)
        session.flush()
        rows = [
            _job(campaign.id, 0, "succeeded", run_s=0.3),
            _job(campaign.id, 1, "succeeded", run_s=7.0),
            _job(campaign.id, 2, "failed", run_s=100.0),
            _job(campaign.id, 3, "running", run_s=2.0),  # lease expired, not yet reaped
            _job(campaign.id, 4, "queued", run_s=None),
            _job(campaign.id, 5, "queued", run_s=None, delayed=True),  # waiting out a retry backoff
            _job(campaign.id, 6, "cancelled", run_s=None),  # cancelled before it ran: no duration
        ]
        session.add_all(rows)
        session.commit()
    families = {f.name: f for f in DatabaseCollector(db).collect()}
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value for f in families.values() for s in f.samples
    }
    assert value(samples, "dalab_jobs", kind="swap_eval", state="succeeded") == 2
    assert value(samples, "dalab_jobs", kind="swap_eval", state="queued") == 2
    assert value(samples, "dalab_queue_depth", state="ready") == 1
    assert value(samples, "dalab_queue_depth", state="delayed") == 1
    assert value(samples, "dalab_jobs_lease_expired") == 1
    assert value(samples, "dalab_campaigns", state="running") == 1
    ok = {"kind": "swap_eval", "state": "succeeded"}
    buckets = {b: value(samples, "dalab_job_duration_seconds_bucket", **ok, le=repr(b)) for b in JOB_BUCKETS}
    assert buckets[0.1] == 0 and buckets[0.5] == 1 and buckets[5.0] == 1 and buckets[10.0] == 2
    assert value(samples, "dalab_job_duration_seconds_count", **ok) == 2
    assert abs(value(samples, "dalab_job_duration_seconds_sum", **ok) - 7.3) < 0.05
    failed = {"kind": "swap_eval", "state": "failed"}
    assert value(samples, "dalab_job_duration_seconds_bucket", **failed, le="60.0") == 0
    assert value(samples, "dalab_job_duration_seconds_bucket", **failed, le="120.0") == 1
    assert (
        "dalab_job_duration_seconds_count",
        (("kind", "swap_eval"), ("state", "cancelled")),
    ) not in samples
