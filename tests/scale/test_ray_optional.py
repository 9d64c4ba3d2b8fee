"""Ray stays optional: choosing the `ray` executor without the extra fails with the install command,
and the executor is only imported when chosen (these tests need no Ray)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from conftest import make_settings

from service.db.session import Database
from service.jobs.executors import make_executor


def test_ray_executor_is_chosen_by_settings_and_needs_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = make_settings(f"sqlite:///{tmp_path / 'dalab.db'}", tmp_path, executor="ray")
    db = Database(settings.resolved_database_url)
    executor = make_executor(settings, db)  # constructing it does not touch Ray
    assert executor.name == "ray" and executor.running() == {}
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(ImportError, match=r"pip install 'drive-anywhere-lab\[ray\]'"):
        executor.start()
    db.dispose()


def test_unknown_executor_names_the_choices(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"executor\n.*'inline', 'local', 'ray' or 'none'"):
        make_settings(f"sqlite:///{tmp_path / 'dalab.db'}", tmp_path, executor="celery")
