"""The `dalab` CLI and the engine-backed endpoints (concepts, features, simulate) on a live server."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import RunningServer
from test_api import png_bytes

from service.cli import main


def run_cli(capsys: pytest.CaptureFixture[str], server: RunningServer, *argv: str) -> tuple[int, str]:
    code = main([*argv, "--url", server.url, "--api-key", server.api_key])
    return code, capsys.readouterr().out


def test_cli_creates_waits_and_exports(server: RunningServer, capsys: pytest.CaptureFixture[str]) -> None:
    code, out = run_cli(
        capsys,
        server,
        "campaign",
        "create",
        "--kind",
        "debug",
        "--concepts",
        "road,car",
        "--trials",
        "2",
        "--horizon",
        "1",
        "--no-filter-unmatched",
        "--wait",
    )
    campaign = json.loads(out)
    assert code == 0 and campaign["status"] == "succeeded" and campaign["progress"]["total"] == 4
    code, out = run_cli(capsys, server, "campaign", "results", str(campaign["id"]), "--csv")
    assert code == 0 and len(out.strip().splitlines()) == 1 + 4
    code, out = run_cli(capsys, server, "campaign", "wait", str(campaign["id"]))
    assert code == 0 and "ranked_concepts" in out
    code, _ = run_cli(capsys, server, "campaign", "status", "999")
    assert code == 2  # the API's 404 problem is printed, not a traceback


def test_concept_map_features_and_simulation(
    server: RunningServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frame = tmp_path / "frame.png"
    frame.write_bytes(png_bytes(32, 48))
    code, out = run_cli(capsys, server, "concepts", "match", str(frame), "car", "road", "tree")
    assert code == 0 and "patches" in out and len(out.strip().splitlines()) == 3
    with server.client() as lab:
        answer = lab.match([frame], ["car", "road"])
        assert answer.grid == (2, 3) and len(answer.frames[0]["labels"]) == 2
        assert lab.match([frame], ["car", "road"], png=True).startswith(b"\x89PNG")
        features = lab.features([frame, frame])
        assert (
            features.text_aligned
            and len(features.features) == 2
            and features.dim == len(features.features[0][0][0])
        )
        encoded = lab.encode(["car", "deer"])
        assert encoded.dim == features.dim and len(encoded.embeddings) == 2
        swap = lab.simulate([frame], {"car": "deer", "road": "snow"})
        assert swap.replaced_fraction == [1.0]  # no threshold: every patch's best source is swapped
        assert sum(swap.replaced_by_concept.values()) == 6
        assert lab.simulate([frame], {"car": "deer"}, threshold=0.5, png=True).startswith(b"\x89PNG")
        bad = lab.http.post(
            "/v1/simulate",
            files=[("frames", ("f.png", frame.read_bytes(), "image/png"))],
            data={"swap": "car -> deer"},
        )
        assert bad.status_code == 422 and "swap" in bad.json()["detail"]
