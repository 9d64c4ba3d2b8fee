"""A `dalab worker` killed with SIGKILL mid-job: the lease expires, another worker re-runs the job,
and exactly one result is stored."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import one_job_campaign, wait_for
from sqlalchemy import func, select

from service.db.models import Campaign, Job, Result
from service.db.session import Database
from service.settings import Settings

TESTS_DIR = Path(__file__).resolve().parent
REPO = TESTS_DIR.parents[1]


def start_worker(settings: Settings) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "DA_DATABASE_URL": settings.resolved_database_url,
        "DA_DATA_DIR": str(settings.data_dir),
        "DA_WORKERS": "1",
        "DA_LEASE_S": "1.5",
        "DA_HEARTBEAT_S": "0.2",
        "DA_POLL_S": "0.05",
        "DA_REAP_EVERY_S": "0.2",
        "DA_RETRY_BACKOFF_S": "0",
        "DA_RUNNER_PLUGINS": "dalab_test_plugin",
        "DA_TEST_TRIAL_S": "0.15",
        "DA_LOG_LEVEL": "warning",
        "PYTHONPATH": os.pathsep.join([str(TESTS_DIR), str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.Popen([sys.executable, "-m", "service.cli", "worker"], env=env, cwd=REPO)


def test_sigkilled_worker_job_reruns_after_lease_expiry(settings: Settings, db: Database) -> None:
    campaign_id = one_job_campaign(db, trials=12)

    def job() -> Job:
        with db.read_session() as session:
            return session.scalars(select(Job).where(Job.campaign_id == campaign_id)).one()

    first = start_worker(settings)
    try:
        running = wait_for(
            lambda: (j := job()).status == "running" and j or None, 60, "the first worker to claim the job"
        )
        assert running.lease_owner is not None and f":{first.pid}:" in running.lease_owner
        time.sleep(0.4)  # mid-job: a few trials done, many to go
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        assert job().status == "running"  # nobody has noticed yet: the lease is still valid
    finally:
        if first.poll() is None:
            first.kill()

    second = start_worker(settings)
    try:
        done = wait_for(lambda: (j := job()).status == "succeeded" and j or None, 60, "the re-run to finish")
    finally:
        second.send_signal(signal.SIGTERM)
        try:
            second.wait(60)  # graceful stop; generous, as a loaded CI machine once needed more than 20 s
        finally:
            if second.poll() is None:
                second.kill()
    assert done.attempt == 2 and f":{second.pid}:" not in (running.lease_owner or "")
    with db.read_session() as session:
        results = session.scalars(select(Result).where(Result.campaign_id == campaign_id)).all()
        campaign_status = session.scalar(select(Campaign.status).where(Campaign.id == campaign_id))
        total = session.scalar(select(func.count()).select_from(Result))
    assert len(results) == 1 and total == 1
    assert results[0].attempt == 2 and results[0].soft_success == 0.7
    assert campaign_status == "succeeded"
