"""Scale tests reuse the service suite's fixtures (SQLite + PostgreSQL databases, live servers) and
add one local Ray for the whole session (`ray.init(num_cpus=2)`, as `.ci/run` provides it)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

SCALE_TESTS = Path(__file__).resolve().parent
SERVICE_TESTS = SCALE_TESTS.parent / "service"
REPO = SCALE_TESTS.parents[1]
sys.path.insert(0, str(SERVICE_TESTS))  # the service suite's conftest helpers and test modules

from conftest import db, db_url, fake_engine, server, settings  # noqa: E402, F401  (fixtures, re-exported)

# Seconds per fake trial inside the Ray actors (their DA_TEST_TRIAL_S, fixed when Ray starts). Not taken
# from dalab_scale_plugin: importing that here would register its runner in this process too.
RAY_TRIAL_S = 0.1


@pytest.fixture(scope="session")
def ray_local() -> Iterator[ModuleType]:
    ray = pytest.importorskip(
        "ray", reason="the `ray` extra is not installed (pip install '.[ray]'; .ci/run installs it)"
    )
    # Ray's worker processes inherit the environment of the node started here, so the runner plugins'
    # folders and the fake trial length are set for that moment only, then restored for other tests.
    saved = {k: os.environ.get(k) for k in ("PYTHONPATH", "DA_TEST_TRIAL_S")}
    paths = [str(SERVICE_TESTS), str(SCALE_TESTS), str(REPO), saved["PYTHONPATH"] or ""]
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    os.environ["DA_TEST_TRIAL_S"] = str(RAY_TRIAL_S)
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    yield ray
    ray.shutdown()


@pytest.fixture
def ray_trial_s() -> float:
    return RAY_TRIAL_S
