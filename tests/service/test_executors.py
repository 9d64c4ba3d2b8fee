"""`local` executor: the API spawns worker processes (spawn start method) that run the campaign."""

from __future__ import annotations

import os
from pathlib import Path

from conftest import make_settings, serve
from test_api import DEBUG


def test_local_worker_processes_run_a_campaign(db_url: str, tmp_path: Path) -> None:
    settings = make_settings(
        db_url, tmp_path / "data", executor="local", workers=2, runner_plugins=["dalab_test_plugin"]
    )
    with serve(settings) as server, server.client() as lab:
        executor = server.app.state.executor
        assert executor.name == "local" and len(executor.pids) == 2
        done = lab.wait(lab.create_campaign(**DEBUG).id, progress=False, timeout_s=120)
        assert done.status == "succeeded", done.error
        workers = {r.provenance["worker"] for r in lab.results(done.id)}
        pids = {int(w.split(":")[1]) for w in workers}
        assert pids <= set(executor.pids) and os.getpid() not in pids
    assert executor.pids == []  # stopped with the server
