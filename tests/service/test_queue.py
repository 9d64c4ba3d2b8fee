"""The jobs table as a queue: atomic claims, fencing by attempt, leases, retries, cancel and resume."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import func, select

from service.db.models import Campaign, Job, Result
from service.db.session import Database
from service.jobs.queue import CampaignStateError, JobOutput, JobQueue, StaleAttemptError


def make_campaign(db: Database, jobs: list[tuple[str, int]], *, max_attempts: int = 3, stage: int = 1) -> int:
    """A running campaign with jobs given as (kind, stage)."""
    with db.session() as session:
        campaign = Campaign(kind="debug", status="running", stage=stage, model_id="m", policy="p")
        session.add(campaign)
        session.flush()
        for i, (kind, job_stage) in enumerate(jobs):
            session.add(
                Job(
                    campaign_id=campaign.id,
                    key=f"{campaign.id}-{i}",
                    kind=kind,
                    stage=job_stage,
                    max_attempts=max_attempts,
                    config={"i": i},
                )
            )
        session.commit()
        return campaign.id


def status_of(db: Database, campaign_id: int) -> tuple[str, str | None]:
    with db.read_session() as session:
        campaign = session.get(Campaign, campaign_id)
        assert campaign is not None
        return campaign.status, campaign.error


def count_results(db: Database, campaign_id: int) -> int:
    with db.read_session() as session:
        return session.scalar(
            select(func.count()).select_from(Result).where(Result.campaign_id == campaign_id)
        )


@pytest.fixture
def queue(db: Database) -> JobQueue:
    return JobQueue(db, lease_s=30, retry_backoff_s=0)


def test_claim_complete_writes_one_result_and_closes_campaign(db: Database, queue: JobQueue) -> None:
    cid = make_campaign(db, [("swap_eval", 1)])
    job = queue.claim("w1")
    assert job is not None and job.attempt == 1 and job.config == {"i": 0}
    assert queue.claim("w2") is None  # nothing else is claimable
    queue.complete(job, JobOutput(soft_success=0.5, metrics={"trials": 2}))
    with pytest.raises(StaleAttemptError):
        queue.complete(job, JobOutput(soft_success=0.9))
    assert count_results(db, cid) == 1
    assert status_of(db, cid) == ("succeeded", None)


def test_stale_worker_cannot_overwrite_newer_attempt(db: Database) -> None:
    cid = make_campaign(db, [("swap_eval", 1)])
    short = JobQueue(db, lease_s=0.05, retry_backoff_s=0)
    stale = short.claim("slow-worker")
    assert stale is not None
    time.sleep(0.1)
    assert short.reap() == 1
    fresh = short.claim("fresh-worker")
    assert fresh is not None and fresh.attempt == stale.attempt + 1
    assert short.heartbeat(stale) == "lost"
    with pytest.raises(StaleAttemptError):
        short.complete(stale, JobOutput(soft_success=0.1))
    short.complete(fresh, JobOutput(soft_success=0.7))
    with db.read_session() as session:
        result = session.scalars(select(Result).where(Result.campaign_id == cid)).one()
    assert (result.attempt, result.soft_success) == (2, 0.7)


def test_failures_retry_with_backoff_then_fail(db: Database) -> None:
    cid = make_campaign(db, [("plan", 1)], max_attempts=2)
    queue = JobQueue(db, lease_s=30, retry_backoff_s=0.2)
    first = queue.claim("w")
    assert first is not None
    assert queue.fail(first, "boom") == "queued"
    assert queue.claim("w") is None  # still backing off
    time.sleep(0.25)
    second = queue.claim("w")
    assert second is not None and second.attempt == 2
    assert queue.fail(second, "boom again") == "failed"
    status, error = status_of(db, cid)
    assert status == "failed" and "plan step failed: boom again" in (error or "")


def test_concurrent_claims_hand_each_job_to_one_worker(db: Database, queue: JobQueue) -> None:
    make_campaign(db, [("swap_eval", 1)] * 30)
    claimed: list[int] = []
    lock = threading.Lock()

    def work(name: str) -> None:
        while (job := queue.claim(name)) is not None:
            with lock:
                claimed.append(job.id)
            queue.complete(job, JobOutput(soft_success=1.0))

    threads = [threading.Thread(target=work, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(claimed) == 30 and len(set(claimed)) == 30


def test_stages_open_in_order(db: Database, queue: JobQueue) -> None:
    cid = make_campaign(db, [("swap_eval", 1), ("swap_eval", 1), ("summarize", 2)])
    a, b = queue.claim("w"), queue.claim("w")
    assert a is not None and b is not None and {a.kind, b.kind} == {"swap_eval"}
    assert queue.claim("w") is None  # the summary waits for stage 1
    queue.complete(a, JobOutput())
    queue.fail(b, "diverged", retry=False)  # a failed evaluation is a result, not a campaign failure
    summary = queue.claim("w")
    assert summary is not None and summary.kind == "summarize"
    queue.complete(summary, JobOutput(record=False))
    assert status_of(db, cid) == ("succeeded", None)


def test_cancel_stops_running_at_boundary_and_resume_requeues(db: Database, queue: JobQueue) -> None:
    cid = make_campaign(db, [("swap_eval", 1)] * 3)
    running = queue.claim("w")
    assert running is not None
    report = queue.cancel_campaign(cid)
    assert (report.cancelled, report.stopping, report.status) == (2, 1, "cancelling")
    assert queue.claim("w") is None
    assert queue.heartbeat(running) == "cancel"
    queue.mark_cancelled(running)
    assert status_of(db, cid)[0] == "cancelled"

    assert queue.resume_campaign(cid, retry_failed=False, max_attempts=3) == 3
    with pytest.raises(CampaignStateError):
        queue.resume_campaign(cid, retry_failed=False, max_attempts=3)
    while (job := queue.claim("w")) is not None:
        queue.complete(job, JobOutput(soft_success=1.0))
    assert status_of(db, cid)[0] == "succeeded"
    assert count_results(db, cid) == 3


def test_reap_fails_jobs_out_of_attempts(db: Database) -> None:
    cid = make_campaign(db, [("swap_eval", 1)], max_attempts=1)
    queue = JobQueue(db, lease_s=0.05, retry_backoff_s=0)
    assert queue.claim("w") is not None
    time.sleep(0.1)
    assert queue.reap() == 1
    with db.read_session() as session:
        job = session.scalars(select(Job).where(Job.campaign_id == cid)).one()
    assert job.status == "failed" and "lease expired" in (job.error or "")
    status, error = status_of(db, cid)
    assert status == "failed" and "all 1 evaluation jobs failed" in (error or "")  # nothing succeeded
