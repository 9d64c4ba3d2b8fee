"""A scripted fake of an OpenAI-compatible server on 127.0.0.1 (a real HTTP server in a thread).

Each request takes the next step of the script, a dict:
    {"content": "..."}                         200 with a chat completion whose message has this text
    {"status": 429, "headers": {...}, "body": "..."}  any status / headers / raw body
    {"hang_s": 5}                              accept, then say nothing for that long
    {"trickle_s": 0.2, "content": "..."}       send headers, then the body one byte per trickle_s
When the script runs out, `then` (if given) answers every further request.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest


def completion(content: str) -> bytes:
    return json.dumps(
        {
            "id": "chatcmpl-fake",
            "object": "chat.completion",
            "model": "fake-model",
            "choices": [
                {"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": content}}
            ],
        }
    ).encode()


class FakeOpenAI:
    def __init__(self) -> None:
        self.requests: list[dict[str, Any]] = []
        self._steps: list[dict[str, Any]] = []
        self._then: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self.release = threading.Event()  # set at teardown so hanging handlers return
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                payload = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                step = fake._next(self.path, payload)
                if "hang_s" in step:
                    fake.release.wait(step["hang_s"])
                    return
                body = step["body"].encode() if "body" in step else completion(step.get("content", ""))
                self.send_response(step.get("status", 200))
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                for name, value in step.get("headers", {}).items():
                    self.send_header(name, value)
                self.end_headers()
                if "trickle_s" in step:
                    for byte in body:
                        if fake.release.wait(step["trickle_s"]):
                            return
                        self.wfile.write(bytes([byte]))
                        self.wfile.flush()
                else:
                    self.wfile.write(body)

            def log_message(self, *args: object) -> None:  # keep pytest output clean
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.base_url = f"http://127.0.0.1:{self.server.server_port}/v1"
        self._thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)
        self._thread.start()

    def script(self, *steps: dict[str, Any], then: dict[str, Any] | None = None) -> None:
        with self._lock:
            self._steps = list(steps)
            self._then = then

    def _next(self, path: str, payload: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            self.requests.append({"path": path, **payload})
            if self._steps:
                return self._steps.pop(0)
            if self._then is not None:
                return self._then
        return {"status": 418, "body": '{"error": "fake server: script exhausted"}'}

    def close(self) -> None:
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def fake_server() -> Iterator[FakeOpenAI]:
    server = FakeOpenAI()
    yield server
    server.close()


@pytest.fixture
def scenario() -> dict[str, str]:
    return {"scene": "rural", "season": "summer", "weather": "dry", "time": "day", "actor": "car"}
