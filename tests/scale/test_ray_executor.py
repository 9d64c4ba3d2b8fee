"""The `ray` executor for real, on a local `ray.init(num_cpus=2)`: campaigns run on long-lived actors,
a killed actor's job comes back through its expired lease, a cancel cancels the Ray tasks, and a
campaign asking for resources no node has fails with a message that says so."""

from __future__ import annotations

import os
import time
from pathlib import Path
from types import ModuleType

import pytest
from conftest import make_settings, one_job_campaign, serve, wait_for
from sqlalchemy import func, select

from service.db.models import Campaign, Job, Result
from service.db.session import Database
from service.settings import Settings

pytestmark = pytest.mark.ray

DEBUG = {
    "kind": "debug",
    "concepts": ["road", "car"],
    "trials": 2,
    "horizon_s": 1.0,
    "filter_unmatched": False,
}


def ray_settings(db_url: str, data_dir: Path, **overrides: object) -> Settings:
    return make_settings(db_url, data_dir, executor="ray", runner_plugins=["dalab_scale_plugin"], **overrides)


def test_campaign_runs_on_ray_actors(ray_local: ModuleType, db_url: str, tmp_path: Path) -> None:
    with serve(ray_settings(db_url, tmp_path / "data")) as server, server.client() as lab:
        executor = server.app.state.executor
        assert executor.name == "ray" and executor.max_actors == 2  # 2 CPUs / 1 CPU per job
        done = lab.wait(lab.create_campaign(**DEBUG).id, progress=False, timeout_s=180)
        assert done.status == "succeeded", done.error
        assert (
            done.progress.succeeded == done.progress.total == 4
        )  # {road}, {car}, {road, car}, image features
        results = lab.results(done.id)
        pids = {r.provenance["pid"] for r in results}
        assert os.getpid() not in pids and 1 <= len(pids) <= 2  # actors, reused across jobs
        assert {r.soft_success for r in results} >= {1.0, 0.7}  # image features; road alone
        assert lab.summary(done.id)["ranked_concepts"][0]["concept"] == "road"
    assert executor.running() == {}  # the server's shutdown stopped the driver and its actors


def test_killed_actor_job_reruns_after_its_lease_expires(
    ray_local: ModuleType, ray_trial_s: float, db_url: str, tmp_path: Path
) -> None:
    from service.jobs.ray_executor import RayExecutor

    # A backoff after the reap keeps the job visibly queued for a moment, so the test can see that it
    # came back through the lease (the reaper's error message), not through a driver-side retry.
    settings = ray_settings(db_url, tmp_path / "data", lease_s=1.5, retry_backoff_s=1.0)
    db = Database(settings.resolved_database_url)
    db.migrate()
    campaign_id = one_job_campaign(db, trials=30)  # 3 s of trials: the kill lands mid-job

    def job() -> Job:
        with db.read_session() as session:
            return session.scalars(select(Job).where(Job.campaign_id == campaign_id)).one()

    executor = RayExecutor(settings, db)
    executor.start()
    try:
        actor = wait_for(lambda: executor.running().get(job().id), 60, "the job to reach an actor")
        time.sleep(5 * ray_trial_s)
        killed_at = time.monotonic()
        ray_local.kill(actor, no_restart=True)
        requeued = wait_for(
            lambda: (j := job()).status == "queued" and j or None, 30, "the reaper to return the job"
        )
        assert time.monotonic() - killed_at >= 0.5  # it waited for the lease, it was not failed at once
        assert requeued.attempt == 1 and "lease expired on attempt 1" in (requeued.error or "")
        # The re-run starts a fresh actor process (torch, the model): on a loaded 2-core host that
        # alone has taken most of a minute, so the wait is generous; the test is about the outcome.
        done = wait_for(lambda: (j := job()).status == "succeeded" and j or None, 180, "the re-run")
    finally:
        executor.stop()
    assert done.attempt == 2
    with db.read_session() as session:
        results = session.scalars(select(Result).where(Result.campaign_id == campaign_id)).all()
        assert session.scalar(select(func.count()).select_from(Result)) == 1
        status = session.scalar(select(Campaign.status).where(Campaign.id == campaign_id))
    assert len(results) == 1 and results[0].attempt == 2 and results[0].soft_success == 0.7
    assert status == "succeeded"
    db.dispose()


def test_cancelling_a_campaign_cancels_its_ray_tasks(
    ray_local: ModuleType, db_url: str, tmp_path: Path
) -> None:
    if db_url.startswith("postgresql"):
        pytest.skip("cancellation goes through the same queue calls; the kill test covers PostgreSQL")
    long_jobs = {**DEBUG, "trials": 200}  # 20 s per job if nothing stopped it
    with serve(ray_settings(db_url, tmp_path / "data")) as server, server.client() as lab:
        campaign = lab.create_campaign(**long_jobs)
        executor = server.app.state.executor
        wait_for(lambda: len(executor.running()) == 2 or None, 120, "two jobs on actors")
        started = time.monotonic()
        lab.cancel(campaign.id)
        done = lab.wait(campaign.id, progress=False, timeout_s=30)
        assert done.status == "cancelled" and time.monotonic() - started < 10
        jobs = lab.jobs(campaign.id)
        assert {j.status for j in jobs} == {"cancelled", "succeeded"}  # the plan job had finished
        assert sum(j.status == "cancelled" and j.attempt == 1 for j in jobs) == 2  # the two that ran
        assert executor.running() == {}


def test_resources_no_node_has_fail_the_campaign(ray_local: ModuleType, db_url: str, tmp_path: Path) -> None:
    if db_url.startswith("postgresql"):
        pytest.skip("a placement check, independent of the database")
    with serve(ray_settings(db_url, tmp_path / "data")) as server, server.client() as lab:
        campaign = lab.create_campaign(**DEBUG, resources={"cpus": 1, "gpus": 1})
        done = lab.wait(campaign.id, progress=False, timeout_s=60, raise_on_failure=False)
    assert done.status == "failed"
    assert (
        "resources" in (done.error or "")
        and "gpus=1" in (done.error or "")
        and "cpus=2" in (done.error or "")
    )
