"""An LLM server (a local fake on loopback) that answers garbage, 429s or nothing at all: the plan
step retries within its deadline, then the campaign fails with an error a person can act on."""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from conftest import make_settings, serve

CHAT = {"kind": "debug", "trials": 1, "horizon_s": 1.0, "filter_unmatched": False}  # no concepts: ask the LLM


class FakeLLM(BaseHTTPRequestHandler):
    mode = "garbage"
    calls = 0

    def do_POST(self) -> None:  # noqa: N802 - the http.server API
        type(self).calls += 1
        self.rfile.read(int(self.headers.get("content-length", 0)))
        if self.mode == "rate_limited":
            self._send(429, {"error": {"message": "slow down"}}, {"Retry-After": "0"})
        elif self.mode == "timeout":
            time.sleep(1.0)  # longer than the client's timeout
            self._send(200, {})
        else:
            content = "Sure! Here are some concepts: road, trees, the sky (definitely not JSON)"
            self._send(
                200,
                {
                    "id": "x",
                    "object": "chat.completion",
                    "model": "fake",
                    "choices": [
                        {
                            "index": 0,
                            "finish_reason": "stop",
                            "message": {"role": "assistant", "content": content},
                        }
                    ],
                },
            )

    def _send(self, status: int, body: dict, headers: dict[str, str] | None = None) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(data)))
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.end_headers()
        with contextlib.suppress(BrokenPipeError):  # the client gave up waiting (the timeout mode)
            self.wfile.write(data)

    def log_message(self, *args: object) -> None:
        return None


@pytest.fixture
def fake_llm() -> Iterator[type[FakeLLM]]:
    handler = type("Handler", (FakeLLM,), {"calls": 0})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    handler.url = f"http://127.0.0.1:{httpd.server_address[1]}/v1"  # type: ignore[attr-defined]
    yield handler
    httpd.shutdown()
    httpd.server_close()


@pytest.mark.parametrize(
    ("mode", "needle"), [("garbage", "JSON"), ("rate_limited", "429"), ("timeout", "timed out")]
)
def test_llm_failures_end_in_a_clear_campaign_error(
    db_url: str, tmp_path: Path, fake_engine: None, fake_llm: type[FakeLLM], mode: str, needle: str
) -> None:
    fake_llm.mode = mode
    settings = make_settings(
        db_url,
        tmp_path / "data",
        llm_base_url=fake_llm.url,  # type: ignore[attr-defined]
        llm_model="fake",
        llm_timeout_s=0.3,
        llm_deadline_s=4.0,
        llm_max_retries=2,
    )
    started = time.monotonic()
    with serve(settings) as server, server.client() as lab:
        campaign = lab.create_campaign(**CHAT)
        failed = lab.wait(campaign.id, progress=False, timeout_s=30, raise_on_failure=False)
    assert time.monotonic() - started < 30
    assert failed.status == "failed"
    assert failed.error is not None and "plan step failed: the LLM gave no usable answer" in failed.error
    assert needle in failed.error
    assert fake_llm.calls >= 2  # it retried (or repaired) before giving up
