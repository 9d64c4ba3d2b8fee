"""Client for any OpenAI-compatible `/v1/chat/completions` server (OpenAI, vLLM, llama.cpp, Ollama, ...).

Structured output degrades step by step, and the step that worked is remembered per client:
`json_schema` (strict) -> `json_object` when the server says it does not support that -> the schema
written into the prompt. A reply that does not validate gets one repair turn that quotes the errors.
Transient failures (429, 5xx, timeouts, refused connections) are retried with jittered exponential
backoff that honours Retry-After. Every call has a total deadline on the monotonic clock; each HTTP
attempt runs in a helper thread the caller stops waiting for at the deadline, so no server behaviour
(silence, a trickle of bytes) can hold the caller past it.
"""

from __future__ import annotations

import email.utils
import json
import logging
import math
import random
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx
from pydantic import BaseModel

import prompts
from service.llm.base import LLM, ChatRequest, describe_error, excerpt, parse_reply
from service.llm.cache import ResponseCache
from service.llm.errors import (
    LLMDeadlineError,
    LLMHTTPError,
    LLMResponseError,
    LLMUnavailableError,
)
from service.llm.schemas import strict_json_schema

log = logging.getLogger(__name__)

OutputMode = Literal["json_schema", "json_object", "prompt_only"]
OUTPUT_MODES: tuple[OutputMode, ...] = ("json_schema", "json_object", "prompt_only")
# Words in a 400 body that mean "I don't do this response_format" rather than "your request is wrong".
_UNSUPPORTED_FORMAT_HINTS = ("response_format", "json_schema", "json_object", "not supported", "unsupported")


def _is_transient(status: int) -> bool:
    # The statuses the OpenAI SDK retries: timeout, conflict, rate limit, any server error.
    return status in (408, 409, 429) or status >= 500


@dataclass(frozen=True)
class _Reply:
    status: int
    headers: httpx.Headers
    body: bytes

    @property
    def text(self) -> str:
        return self.body.decode(errors="replace")


class _Failure(Exception):
    """One attempt that may succeed if tried again."""


class OpenAIChatLLM(LLM):
    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        *,
        timeout_s: float = 30.0,
        deadline_s: float = 120.0,
        max_retries: int = 3,
        cache: ResponseCache | None = None,
        http_client: httpx.Client | None = None,
        seed: int = 0,
        backoff_s: float = 0.5,
        backoff_max_s: float = 8.0,
    ) -> None:
        """`base_url` is the API root, as for the OpenAI SDK (e.g. `http://127.0.0.1:8000/v1`)."""
        parts = urlsplit(base_url) if isinstance(base_url, str) else None
        if parts is None or parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(
                f"base_url must be an http(s) URL such as 'http://host:8000/v1', got {base_url!r}"
            )
        if not isinstance(model, str) or not model.strip():
            raise ValueError(f"model must be a non-empty model name, got {model!r}")
        for name, value in (("timeout_s", timeout_s), ("deadline_s", deadline_s)):
            _check_seconds(name, value, allow_zero=False)
        for name, value in (("backoff_s", backoff_s), ("backoff_max_s", backoff_max_s)):
            _check_seconds(name, value, allow_zero=True)
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or not 0 <= max_retries <= 20:
            raise ValueError(f"max_retries must be an integer in 0..20, got {max_retries!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"seed must be an integer, got {seed!r}")

        self.model = model
        self.cache = cache
        self.endpoint = base_url.rstrip("/") + "/chat/completions"
        self.timeout_s = float(timeout_s)
        self.deadline_s = float(deadline_s)
        self.max_retries = max_retries
        self.seed = seed
        self.backoff_s = float(backoff_s)
        self.backoff_max_s = float(backoff_max_s)
        self._headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._owns_client = http_client is None
        self._client = http_client if http_client is not None else httpx.Client()
        self._mode_index = 0  # index into OUTPUT_MODES; only moves forward, when the server refuses a mode
        self._jitter = random.Random()

    @property
    def output_mode(self) -> OutputMode:
        return OUTPUT_MODES[self._mode_index]

    def close(self) -> None:
        if self._owns_client:
            self._client.close()

    def __enter__(self) -> OpenAIChatLLM:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- one call ---------------------------------------------------------------------------------

    def _generate(self, request: ChatRequest) -> tuple[str, BaseModel]:
        call = _Call(start=time.monotonic(), deadline_s=self.deadline_s)
        history: list[dict[str, str]] = []  # the repair turn, once used
        while True:
            mode = self.output_mode
            payload = self._payload(request, mode, history)
            reply = self._send_with_retries(payload, call)
            if (
                reply.status == 400
                and self._mode_index < len(OUTPUT_MODES) - 1
                and _says_unsupported(reply.body)
            ):
                self._mode_index += 1
                log.warning(
                    "%s refused response_format %s; using %s from now on: %s",
                    self.endpoint,
                    mode,
                    self.output_mode,
                    excerpt(reply.text),
                )
                continue
            if reply.status >= 400:
                raise LLMHTTPError(
                    self._where(
                        call,
                        f"was refused with HTTP {reply.status}: {excerpt(reply.text)}",
                        _hint(reply.status),
                    ),
                    reply.status,
                )
            content = self._content(reply, call)
            try:
                return content, parse_reply(content, request.schema)
            except ValueError as error:
                if history:
                    raise LLMResponseError(
                        self._where(
                            call,
                            f"gave a {request.task} reply that is not a valid {request.schema.__name__} "
                            f"even after one repair turn ({describe_error(error)}); "
                            f"last reply: {excerpt(content)!r}",
                            "Try a stronger model or a server with structured-output support",
                        )
                    ) from error
                log.info(
                    "%s: invalid %s reply, asking for a repair: %s",
                    self.endpoint,
                    request.task,
                    describe_error(error),
                )
                repair = prompts.load("repair").render(
                    {"error": describe_error(error), "schema": _schema_text(request.schema)}
                )
                history = [{"role": "assistant", "content": content}, *repair]

    def _payload(
        self, request: ChatRequest, mode: OutputMode, history: list[dict[str, str]]
    ) -> dict[str, Any]:
        messages = [dict(message) for message in request.messages]
        payload: dict[str, Any] = {"model": self.model, "temperature": 0, "seed": self.seed}
        if mode == "json_schema":
            payload["response_format"] = {
                "type": "json_schema",
                "json_schema": {
                    "name": request.schema.__name__,
                    "schema": strict_json_schema(request.schema),
                    "strict": True,
                },
            }
        elif mode == "json_object":
            payload["response_format"] = {"type": "json_object"}
        else:
            instructions = prompts.load("prompt_only").render({"schema": _schema_text(request.schema)})
            messages = _merge_system(messages, instructions)
        payload["messages"] = [*messages, *history]
        return payload

    def _content(self, reply: _Reply, call: _Call) -> str:
        hint = "Is base_url the API root of an OpenAI-compatible server (usually ending in /v1)?"
        try:
            message = json.loads(reply.body)["choices"][0]["message"]
        except (ValueError, KeyError, IndexError, TypeError) as error:
            raise LLMResponseError(
                self._where(
                    call,
                    f"answered HTTP {reply.status} with a body that is not a chat completion "
                    f"({type(error).__name__}): {excerpt(reply.text)!r}",
                    hint,
                )
            ) from None
        if not isinstance(message, dict):
            raise LLMResponseError(self._where(call, f"answered a malformed message {message!r}", hint))
        if message.get("refusal"):
            raise LLMResponseError(
                self._where(
                    call,
                    f"refused to answer: {message['refusal']!r}",
                    "Rephrase the prompt template or use another model",
                )
            )
        content = message.get("content")
        if not isinstance(content, str):
            raise LLMResponseError(self._where(call, f"answered without text content: {message!r}", hint))
        return content

    # --- HTTP with retries and the deadline -----------------------------------------------------------

    def _send_with_retries(self, payload: dict[str, Any], call: _Call) -> _Reply:
        """The first non-transient reply; raises when retries or the deadline run out."""
        for retry in range(self.max_retries + 1):
            remaining = call.remaining()
            if remaining <= 0:  # a mode fallback or repair turn used the rest
                raise self._out_of_time(call)
            call.attempts += 1
            try:
                reply = self._send_once(payload, remaining)
            except _Failure as failure:
                call.last_problem = str(failure)
                delay = self._backoff(retry)
            else:
                if not _is_transient(reply.status):
                    return reply
                call.last_problem = f"HTTP {reply.status}: {excerpt(reply.text)}"
                delay = retry_after_s(reply.headers)
                delay = self._backoff(retry) if delay is None else delay
            if call.remaining() <= 0:
                raise self._out_of_time(call)
            if retry == self.max_retries:
                break
            if delay >= call.remaining():
                raise LLMDeadlineError(
                    self._where(
                        call,
                        f"cannot wait {delay:.2f} s before the next try within its {self.deadline_s:g} s "
                        f"deadline (last problem: {call.last_problem})",
                        _DEADLINE_HINT,
                    )
                )
            log.info("%s: %s; retrying in %.2f s", self.endpoint, call.last_problem, delay)
            time.sleep(delay)
        raise LLMUnavailableError(
            self._where(
                call,
                f"kept failing (last problem: {call.last_problem})",
                "Check that the server is up and not overloaded, or raise max_retries / deadline_s",
            )
        )

    def _send_once(self, payload: dict[str, Any], budget_s: float) -> _Reply:
        """One POST that returns or fails within `budget_s` whatever the server does."""
        stop_at = time.monotonic() + budget_s
        per_read = min(self.timeout_s, budget_s)
        outcome: list[_Reply | Exception] = []

        def attempt() -> None:
            try:
                with self._client.stream(
                    "POST",
                    self.endpoint,
                    json=payload,
                    headers=self._headers,
                    timeout=httpx.Timeout(per_read),
                ) as response:
                    body = bytearray()
                    # httpx timeouts bound each read, not the total: check the clock between chunks.
                    for chunk in response.iter_bytes():
                        body += chunk
                        if time.monotonic() > stop_at:
                            raise _Failure(f"the response was still arriving after {budget_s:.2f} s")
                    outcome.append(_Reply(response.status_code, response.headers, bytes(body)))
            except Exception as error:  # handed to the caller's thread, which decides
                outcome.append(error)

        worker = threading.Thread(target=attempt, name="llm-http", daemon=True)
        worker.start()
        worker.join(budget_s)
        if not outcome:  # still running: abandoned; its own timeouts and clock checks end it soon
            raise _Failure(f"no complete response within {budget_s:.2f} s")
        result = outcome[0]
        if isinstance(result, _Reply):
            return result
        if isinstance(result, _Failure):
            raise result
        if isinstance(result, httpx.TimeoutException):
            raise _Failure(f"timed out after {per_read:.2f} s ({type(result).__name__})") from result
        if isinstance(result, httpx.RequestError):  # refused connection, reset, bad chunking, ...
            raise _Failure(f"{type(result).__name__}: {result}") from result
        raise result

    def _out_of_time(self, call: _Call) -> LLMDeadlineError:
        return LLMDeadlineError(
            self._where(
                call,
                f"ran out of its {self.deadline_s:g} s deadline (last problem: {call.last_problem})",
                _DEADLINE_HINT,
            )
        )

    def _backoff(self, retry: int) -> float:
        # "Equal jitter": at least half the exponential step, so retries from many workers spread out.
        step = min(self.backoff_max_s, self.backoff_s * 2**retry)
        return step / 2 + self._jitter.uniform(0, step / 2)

    def _where(self, call: _Call, what: str, hint: str) -> str:
        return (
            f"LLM POST {self.endpoint} (model {self.model!r}) {what}; {call.attempts} HTTP "
            f"attempt(s) in {time.monotonic() - call.start:.2f} s. {hint}"
        )


@dataclass
class _Call:
    start: float
    deadline_s: float
    attempts: int = 0
    last_problem: str = "none"

    def remaining(self) -> float:
        return self.start + self.deadline_s - time.monotonic()


_DEADLINE_HINT = "The server is too slow or unreachable; raise deadline_s / timeout_s or check the server"


def retry_after_s(headers: httpx.Headers) -> float | None:
    """Seconds a 429/503 asks us to wait: `retry-after-ms` (OpenAI), else `Retry-After` (seconds or date)."""
    milliseconds = headers.get("retry-after-ms")
    if milliseconds is not None:
        try:
            return max(0.0, float(milliseconds) / 1000)
        except ValueError:
            pass
    value = headers.get("retry-after")
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = when.timestamp() - time.time()
    return max(0.0, seconds) if math.isfinite(seconds) else None


def _says_unsupported(body: bytes) -> bool:
    text = body.decode(errors="replace").lower()
    return any(hint in text for hint in _UNSUPPORTED_FORMAT_HINTS)


def _hint(status: int) -> str:
    if status in (401, 403):
        return "Check api_key (DA_LLM_API_KEY) and that it may use this model"
    if status == 404:
        return "Check base_url (the API root, usually ending in /v1) and the model name"
    return "The request was rejected as sent; the server's message above says why"


def _schema_text(schema: type[BaseModel]) -> str:
    return json.dumps(schema.model_json_schema(), ensure_ascii=False)


def _merge_system(messages: list[dict[str, str]], instructions: list[dict[str, str]]) -> list[dict[str, str]]:
    """Append system instructions to the first system message: many chat templates accept only one."""
    extra = "\n\n".join(message["content"] for message in instructions)
    if messages and messages[0]["role"] == "system":
        return [{"role": "system", "content": messages[0]["content"] + "\n\n" + extra}, *messages[1:]]
    return [{"role": "system", "content": extra}, *messages]


def _check_seconds(name: str, value: object, *, allow_zero: bool) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number of seconds {bound}, got {value!r}")
