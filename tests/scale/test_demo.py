"""`dalab demo` end to end in a subprocess, as `make demo` runs it: a server on loopback, a debug campaign
through the client, the table, the report with plots and a concept map, and the server stopped.

The engine is swapped for the service suite's deterministic runner and a random-init model, so this
tests the demo's plumbing; the real engine path is `tests/service/test_engine_e2e.py`."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from test_api import png_bytes

REPO = Path(__file__).resolve().parents[2]
SERVICE_TESTS = REPO / "tests" / "service"


def test_demo_runs_a_campaign_writes_the_report_and_stops(tmp_path: Path) -> None:
    frame = tmp_path / "frame.png"
    frame.write_bytes(png_bytes(96, 160))
    out = tmp_path / "report"
    env = {
        **os.environ,
        "DA_RUNNER_PLUGINS": "dalab_test_plugin",
        "DA_TEST_TRIAL_S": "0",
        "PYTHONPATH": os.pathsep.join([str(SERVICE_TESTS), str(REPO), os.environ.get("PYTHONPATH", "")]),
        "DA_DATABASE_URL": "postgresql+psycopg://nobody@127.0.0.1:1/ignored",  # the demo must not use it
    }
    argv = ["--out", str(out), "--model", "random:clip-tiny", "--n-concepts", "3", "--trials", "2"]
    argv += ["--horizon", "1", "--workers", "1", "--frame", str(frame), "--no-filter-unmatched"]
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", *argv],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert re.search(r"^label\s+soft_success\s+trials", done.stdout, re.M), done.stdout
    assert re.search(r"^image features\s+1\.000\s+2\s", done.stdout, re.M)
    url = re.search(r"server (http://127\.0\.0\.1:\d+)", done.stdout)
    assert url is not None
    with pytest.raises(httpx.ConnectError):  # stopped: nothing listens on its port any more
        httpx.get(f"{url.group(1)}/v1/health", timeout=2)

    report = (out / "report.md").read_text()
    for section in (
        "## Results",
        "## Concepts ranked by marginal effect",
        "## Plots",
        "## Per-patch concept map",
    ):
        assert section in report
    assert "| image features | 1.000 | 2 |" in report
    for image in ("marginal_effects.png", "concept_map.png", "frame.png"):
        assert f"]({image})" in report and (out / image).read_bytes().startswith(b"\x89PNG")
    # Counted inside the worker process, read through the server's /metrics: multiprocess mode works.
    assert 'dalab_job_attempts_total{kind="swap_eval",outcome="succeeded"} 8.0' in report
    assert (out / "results.csv").read_text().count("\n") == 1 + 8  # header, 2^3 - 1 subsets, baseline
