"""Structured logs: one JSON object per line, with the campaign and job ids of the job being run."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import make_settings

from service.db.models import Campaign, Job
from service.db.session import Database
from service.jobs.runners import RUNNERS, JobContext, builtin_runners
from service.jobs.worker import Worker
from service.observability import configure_logging, log_fields
from service.settings import Settings


@pytest.fixture
def json_root(tmp_path: Path) -> Iterator[io.StringIO]:
    """The root logging `dalab serve` installs with DA_LOG_FORMAT=json, writing into a buffer."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    configure_logging(make_settings(f"sqlite:///{tmp_path / 'x.db'}", tmp_path, log_format="json"))
    buffer = io.StringIO()
    root.handlers[0].setStream(buffer)  # type: ignore[attr-defined]
    try:
        yield buffer
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)


def lines(buffer: io.StringIO) -> list[dict[str, object]]:
    return [json.loads(line) for line in buffer.getvalue().splitlines() if line.strip()]


def test_records_are_json_with_context_extra_fields_and_traceback(
    json_root: io.StringIO,
) -> None:
    log = logging.getLogger("dalab.test")
    with log_fields(campaign_id=7, job_id=42):
        log.info("claimed %s", "job", extra={"worker": "w1"})
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            log.exception("failed")
    log.warning("outside")
    first, second, third = lines(json_root)
    assert first["message"] == "claimed job" and first["level"] == "info" and first["logger"] == "dalab.test"
    assert first["campaign_id"] == 7 and first["job_id"] == 42 and first["worker"] == "w1"
    assert "RuntimeError: boom" in str(second["exc"]) and second["job_id"] == 42
    assert "job_id" not in third and str(third["ts"]).endswith("+00:00")


def test_worker_logs_carry_the_job_ids(
    json_root: io.StringIO, settings: Settings, db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(ctx: JobContext) -> None:
        raise ValueError("simulator exploded")

    builtin_runners()
    monkeypatch.setitem(RUNNERS, "swap_eval", broken)
    with db.session() as session:
        campaign = Campaign(kind="debug", status="running", stage=1, model_id="m", policy="p")
        session.add(campaign)
        session.flush()
        session.add(Job(campaign_id=campaign.id, key="k" * 64, kind="swap_eval", stage=1, config={}))
        session.commit()
        campaign_id = campaign.id
    assert Worker(settings, db).drain(max_jobs=1) == 1
    failure = next(entry for entry in lines(json_root) if "simulator exploded" in str(entry["message"]))
    assert (
        failure["campaign_id"] == campaign_id and failure["attempt"] == 1 and failure["kind"] == "swap_eval"
    )
    assert failure["level"] == "warning" and isinstance(failure["job_id"], int)
