"""The product path with the real engine: a `debug` campaign on DriveWorld, closed-loop evaluation
with latent subset transforms, summary through the client. Runs once the engine pieces it needs
(DriveWorld, the built-in model's weights, the shipped `ours` policy) are installed."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import make_settings, serve


def engine_missing() -> str | None:
    try:
        from da_engine.policy.checkpoint import resolve_policy_path
        from da_engine.world import DriveWorld  # noqa: F401

        resolve_policy_path("ours")
        from da_engine.models import load_model

        load_model("mini")
    except (ImportError, ValueError, OSError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


@pytest.mark.slow
def test_debug_campaign_on_driveworld(db_url: str, tmp_path: Path) -> None:
    if db_url.startswith("postgresql"):
        pytest.skip("the engine path is database-independent; the queue tests cover PostgreSQL")
    missing = engine_missing()
    if missing is not None:
        pytest.skip(f"engine piece not installed yet: {missing}")
    settings = make_settings(
        db_url, tmp_path / "data", model_id="mini", policy="ours", lease_s=120, heartbeat_s=2
    )
    with serve(settings) as server, server.client() as lab:
        campaign = lab.create_campaign(
            kind="debug", concepts=["road", "car", "tree"], trials=2, horizon_s=1.0
        )
        done = lab.wait(campaign.id, progress=False, timeout_s=600)
        assert done.status == "succeeded", done.error
        summary = lab.summary(campaign.id)
        assert summary["image_features"] is not None and 0 <= summary["image_features"] <= 1
        assert {item["concept"] for item in summary["ranked_concepts"]} <= {"road", "car", "tree"}
        rows = lab.result_rows(campaign.id)
        assert rows and all(0 <= float(r["soft_success"]) <= 1 for r in rows)
