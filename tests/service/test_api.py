"""The REST API against a real uvicorn server and a real database (SQLite and PostgreSQL)."""

from __future__ import annotations

import datetime as dt
import io
import struct
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import RunningServer, make_settings, serve
from PIL import Image

from service.api.deps import PrincipalCache
from service.app import create_app
from service.client import ApiError
from service.db.session import SQLITE_MAX_OVERFLOW, SQLITE_POOL_SIZE
from service.security import Principal

DEBUG = {
    "kind": "debug",
    "concepts": ["road", "car", "tree"],
    "trials": 2,
    "horizon_s": 1.0,
    "filter_unmatched": False,
}


def png_bytes(height: int = 32, width: int = 48, seed: int = 0) -> bytes:
    pixels = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    return buffer.getvalue()


def bomb_png(width: int = 100_000, height: int = 100_000) -> bytes:
    """A tiny PNG whose header claims a huge image (IDAT content is irrelevant: decoding is refused first)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def test_keys_and_scopes(server: RunningServer) -> None:
    anonymous = httpx.get(f"{server.url}/v1/campaigns")
    assert anonymous.status_code == 401
    assert anonymous.headers["content-type"].startswith("application/problem+json")
    assert "API key" in anonymous.json()["detail"]
    assert httpx.get(f"{server.url}/v1/health").json()["status"] == "ok"  # the only open endpoint
    assert (
        httpx.get(f"{server.url}/v1/jobs", headers={"Authorization": "Bearer dal_wrong"}).status_code == 401
    )

    with server.client() as admin:
        reader_key = admin.create_key("reader", ["read"]).secret
        writer = admin.create_key("writer", ["read", "write"])
    assert reader_key and writer.secret
    with server.client(reader_key) as reader:
        assert reader.campaigns() == []
        with pytest.raises(ApiError) as denied:
            reader.create_campaign(**DEBUG)
        assert denied.value.status == 403 and "'write'" in denied.value.problem["detail"]
    with server.client(writer.secret) as writer_client, pytest.raises(ApiError) as not_admin:
        writer_client.create_key("another", ["read"])
    assert not_admin.value.status == 403
    key_file = server.settings.resolved_key_file
    assert key_file.stat().st_mode & 0o777 == 0o600


def test_revoked_key_is_refused_at_once(server: RunningServer) -> None:
    with server.client() as admin:
        created = admin.create_key("short-lived", ["read"])
        assert created.secret
        with server.client(created.secret) as reader:
            assert reader.campaigns() == []  # authenticated, so now in the server's key cache
            admin.revoke_key(created.id)
            with pytest.raises(ApiError) as refused:
                reader.campaigns()
        assert refused.value.status == 401 and "revoked" in refused.value.problem["detail"]
        assert created.id not in {key.id for key in admin.keys()}  # noqa: SIM118 (a client call)


def test_key_cache_forgets_revoked_keys() -> None:
    cache = PrincipalCache(ttl_s=60.0)
    revoked = Principal(key_id=1, name="revoked", scopes=frozenset({"read"}))
    kept = Principal(key_id=2, name="kept", scopes=frozenset({"read"}))
    cache.put("secret-1", revoked, cache.generation)
    cache.put("secret-2", kept, cache.generation)
    started = cache.generation  # a lookup of secret-1 that read the row before the revocation...
    cache.forget(1)
    assert cache.get("secret-1") is None and cache.get("secret-2") == kept
    cache.put("secret-1", revoked, started)  # ...and finishes after it puts nothing back
    assert cache.get("secret-1") is None
    expiring = PrincipalCache(ttl_s=0.0)
    expiring.put("secret-2", kept, expiring.generation)
    assert expiring.get("secret-2") is None  # and entries expire after ttl_s


def test_route_templates_do_not_overlap(tmp_path: Path) -> None:
    """`create_app` includes the polled routers first; that changes nothing only while no request
    path can match the templates of two routes."""
    app = create_app(make_settings(f"sqlite:///{tmp_path / 'routes.db'}", tmp_path), run_executor=False)
    templates = [path.strip("/").split("/") for path in app.openapi()["paths"]]

    def overlap(a: list[str], b: list[str]) -> bool:
        return len(a) == len(b) and all(x == y or "{" in x or "{" in y for x, y in zip(a, b, strict=True))

    clashes = [(a, b) for i, a in enumerate(templates) for b in templates[i + 1 :] if overlap(a, b)]
    assert clashes == []


def test_debug_campaign_runs_to_a_summary(server: RunningServer) -> None:
    with server.client() as lab:
        response = lab.http.post("/v1/campaigns", json=DEBUG)
        assert response.status_code == 202
        assert response.headers["location"] == f"/v1/campaigns/{response.json()['id']}"
        campaign_id = response.json()["id"]
        done = lab.wait(campaign_id, progress=False, timeout_s=60)
        assert done.status == "succeeded", done.error
        assert (
            done.progress.total == 1 + 7 and done.progress.succeeded == 8
        )  # image features + 2^3 - 1 subsets

        summary = lab.summary(campaign_id)
        ranked = [item["concept"] for item in summary["ranked_concepts"]]
        assert ranked[0] == "road" and ranked[1] == "car"  # the fake policy needs road, then car
        assert summary["image_features"] == 1.0
        assert summary["failures_by_maneuver"]["lane_stable"] > 0

        sets = lab.concept_sets(campaign_id)
        assert sets[0].role == "source" and sets[0].concepts == ["road", "car", "tree"]
        rows = lab.result_rows(campaign_id)
        assert len(rows) == 8 and {"soft_success", "param_subset", "failures_lane_stable"} <= rows[0].keys()
        plots = lab.artifacts(campaign_id)
        assert {a.name for a in plots} >= {"marginal_effects.png", "failures_by_maneuver.png"}
        assert lab.artifact_bytes(plots[0].id).startswith(b"\x89PNG")


def test_campaign_get_has_the_body_of_create_and_list(server: RunningServer) -> None:
    """GET /v1/campaigns/{id} builds its body from Core rows; create and list, from ORM objects."""
    with server.client() as lab:
        created = lab.http.post("/v1/campaigns", json={**DEBUG, "name": "same body"}).json()
        got = lab.http.get(f"/v1/campaigns/{created['id']}").json()
        listed = next(c for c in lab.http.get("/v1/campaigns").json()["items"] if c["id"] == created["id"])
    assert set(got) == set(created) == set(listed)
    # The worker runs the campaign meanwhile, so only what it never changes must be equal.
    fixed = set(created) - {"status", "stage", "progress", "updated_at", "finished_at", "error"}
    assert {k: got[k] for k in fixed} == {k: created[k] for k in fixed} == {k: listed[k] for k in fixed}
    assert got["name"] == "same body"
    assert dt.datetime.fromisoformat(got["created_at"]).utcoffset() == dt.timedelta(0)


def test_polled_campaign_get_never_waits_for_the_main_pool(server: RunningServer) -> None:
    """On SQLite the polled GET reads on the event loop: with every connection of the main pool held
    (thread-pool requests that the blocked loop would have to finish), it still answers at once."""
    db = server.app.state.db
    if db.dialect != "sqlite":
        pytest.skip("PostgreSQL reads take the thread pool")
    with server.client() as lab:
        created = lab.http.post("/v1/campaigns", json=DEBUG).json()
        held = [db.engine.connect() for _ in range(SQLITE_POOL_SIZE + SQLITE_MAX_OVERFLOW)]
        try:
            started = time.monotonic()
            got = lab.http.get(f"/v1/campaigns/{created['id']}")
            waited = time.monotonic() - started
        finally:
            for conn in held:
                conn.close()
    assert got.status_code == 200 and got.json()["id"] == created["id"]
    assert waited < 5  # the main pool's checkout would have waited its 30 s timeout


def test_rerun_campaign_reuses_results_by_key(server: RunningServer) -> None:
    with server.client() as lab:
        first = lab.wait(lab.create_campaign(**DEBUG).id, progress=False, timeout_s=60)
        second = lab.wait(lab.create_campaign(**DEBUG).id, progress=False, timeout_s=60)
        assert first.status == second.status == "succeeded"
        assert len(lab.results()) == 8  # the second campaign stored nothing new
        assert len(lab.result_rows(second.id)) == 8


def test_idempotency_key_gives_one_campaign(server: RunningServer) -> None:
    with server.client() as lab:
        a = lab.create_campaign(idempotency_key="run-42", **DEBUG)
        b = lab.create_campaign(idempotency_key="run-42", **DEBUG)
        assert a.id == b.id
        assert len(lab.campaigns()) == 1
        with pytest.raises(ApiError) as reused:
            lab.create_campaign(idempotency_key="run-42", **{**DEBUG, "trials": 3})
        assert reused.value.status == 422 and "different request body" in reused.value.problem["detail"]


def test_dry_run_plans_without_queueing(server: RunningServer) -> None:
    with server.client() as lab:
        plan = lab.plan_campaign(
            kind="debug",
            concepts=["road", "car", "tree", "sky", "dark", "a very long phrase that is no concept at all"],
            budget=15,
            filter_unmatched=False,
        )
        assert plan.job_count == 1 + 15  # image features + the budgeted design
        removed = plan.concept_sets[0].removed
        assert removed and removed[0]["reason"] == "too_long"
        assert len({job.key for job in plan.jobs}) == len(plan.jobs)
        assert lab.campaigns() == []
        again = lab.plan_campaign(
            kind="debug", concepts=["road", "car", "tree", "sky", "dark"], budget=15, filter_unmatched=False
        )
        assert [j.key for j in again.jobs] == [j.key for j in plan.jobs]  # deterministic keys


def test_lists_paginate_filter_sort_and_export(server: RunningServer) -> None:
    with server.client() as lab:
        campaign = lab.wait(lab.create_campaign(**DEBUG).id, progress=False, timeout_s=60)
        seen, cursor = [], None
        while True:
            page = lab.http.get(
                "/v1/results",
                params={
                    "campaign_id": campaign.id,
                    "sort": "-soft_success",
                    "limit": 3,
                    **({"cursor": cursor} if cursor else {}),
                },
            ).json()
            seen += [item["soft_success"] for item in page["items"]]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert len(seen) == 8 and seen == sorted(seen, reverse=True)
        high = lab.http.get(
            "/v1/results", params={"campaign_id": campaign.id, "min_soft_success": 0.7}
        ).json()
        assert all(item["soft_success"] >= 0.7 for item in high["items"]) and high["items"]
        failed = lab.http.get("/v1/jobs", params={"campaign_id": campaign.id, "status": "failed"}).json()
        assert failed["items"] == []
        csv_text = lab.http.get(
            "/v1/results", params={"campaign_id": campaign.id}, headers={"Accept": "text/csv"}
        ).text
        assert csv_text.splitlines()[0].startswith("result_id,") and len(csv_text.splitlines()) == 9
        bad = lab.http.get("/v1/results", params={"sort": "colour"})
        assert bad.status_code == 422 and "sort" in bad.json()["detail"]
        assert lab.http.get("/v1/results", params={"cursor": "garbage"}).status_code == 422


def test_limits_answer_4xx_naming_the_limit(db_url: str, tmp_path: Path, fake_engine: None) -> None:
    settings = make_settings(
        db_url,
        tmp_path / "data",
        max_upload_bytes=200_000,
        max_frames=2,
        max_image_pixels=64 * 64,
        max_campaign_jobs=20,
    )
    with serve(settings) as server, server.client() as lab:

        def post(files: list[tuple[str, tuple[str, bytes, str]]]) -> httpx.Response:
            return lab.http.post("/v1/concepts/match", files=files, data={"concepts": "car,road"})

        big = post([("image", ("a.png", b"\0" * 300_000, "image/png"))])
        assert big.status_code == 413 and big.json()["limit"] == "max_upload_bytes"
        many = post([("image", (f"{i}.png", png_bytes(), "image/png")) for i in range(3)])
        assert many.status_code == 413 and many.json()["limit"] == "max_frames"
        bomb = post([("image", ("bomb.png", bomb_png(), "image/png"))])
        assert bomb.status_code == 413 and bomb.json()["limit"] == "max_image_pixels"
        corrupt = post([("image", ("x.png", b"\x89PNG\r\n\x1a\nnot really", "image/png"))])
        assert corrupt.status_code == 422 and "not a decodable image" in corrupt.json()["detail"]
        long = lab.http.post("/v1/concepts/encode", json={"texts": ["x" * 100]})
        assert long.status_code == 422 and long.json()["limit"] == "max_concept_chars"
        too_many_jobs = lab.http.post("/v1/campaigns", json={**DEBUG, "budget": 50})
        assert too_many_jobs.status_code == 422 and too_many_jobs.json()["limit"] == "max_campaign_jobs"
        planned_too_big = lab.http.post(
            "/v1/campaigns",
            json={**DEBUG, "concepts": ["road", "car", "tree", "sky", "dark", "house"], "dry_run": True},
        )
        assert planned_too_big.status_code == 422 and planned_too_big.json()["limit"] == "max_campaign_jobs"


def test_writes_are_rate_limited_per_key(db_url: str, tmp_path: Path, fake_engine: None) -> None:
    settings = make_settings(db_url, tmp_path / "data", write_rate_per_minute=3)
    with serve(settings) as server, server.client() as lab:
        statuses = [lab.http.post("/v1/campaigns", json={"kind": "nonsense"}).status_code for _ in range(4)]
        assert statuses == [422, 422, 422, 429]
        throttled = lab.http.post("/v1/campaigns", json=DEBUG)
        assert throttled.status_code == 429 and throttled.json()["limit"] == "write_rate_per_minute"
        assert int(throttled.headers["retry-after"]) >= 1
        assert lab.http.get("/v1/campaigns").status_code == 200  # reads are not limited


def test_invalid_campaign_requests_are_explained(server: RunningServer) -> None:
    with server.client() as lab:
        for body, needle in (
            ({"kind": "counterfactual"}, "swap"),
            ({"kind": "debug", "swap": {"car": "deer"}}, "swap applies to kinds"),
            ({"kind": "debug", "scenario": "mars-base"}, "scenario"),
            ({"kind": "debug", "trials": 0}, "trials"),
        ):
            response = lab.http.post("/v1/campaigns", json={**body, "dry_run": True})
            assert response.status_code == 422, body
            assert response.headers["content-type"].startswith("application/problem+json")
            assert needle in response.json()["detail"], response.json()
        missing = lab.http.get("/v1/campaigns/999")
        assert missing.status_code == 404
        assert missing.headers["content-type"].startswith("application/problem+json")
        assert missing.json()["detail"] == "campaign 999 does not exist"


def test_cancel_stops_at_trial_boundary_and_resume_finishes(
    server: RunningServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DA_TEST_TRIAL_S", "0.1")
    with server.client() as lab:
        campaign = lab.create_campaign(**{**DEBUG, "trials": 20})
        for _event, state in lab.events(campaign.id):
            if state["progress"]["running"]:
                break
        report = lab.cancel(campaign.id)
        assert report.stopping == 1 and report.status == "cancelling"
        cancelled = lab.wait(campaign.id, progress=False, timeout_s=30)
        assert cancelled.status == "cancelled" and cancelled.progress.succeeded == 0
        jobs = lab.jobs(campaign.id, status="cancelled")
        assert any("trial boundary" in (j.error or "") for j in jobs)

        monkeypatch.setenv("DA_TEST_TRIAL_S", "0")
        resumed = lab.resume(campaign.id)
        assert resumed.status == "running"
        finished = lab.wait(campaign.id, progress=False, timeout_s=60)
        assert finished.status == "succeeded" and finished.progress.succeeded == 8
