"""What can go wrong in an LLM call. Every message says where (URL, model), what failed, how many
attempts were made and what to try next, so a person reading a failed campaign can act on it."""

from __future__ import annotations


class LLMError(RuntimeError):
    """Base class: the LLM call did not produce a validated answer."""


class LLMHTTPError(LLMError):
    """The server refused the request (a 4xx other than 408/429): retrying the same request won't help."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class LLMUnavailableError(LLMError):
    """Every attempt met 429, 5xx, a timeout or a connection error."""


class LLMDeadlineError(LLMError, TimeoutError):
    """The call's total deadline passed (or a Retry-After would outlast it)."""


class LLMResponseError(LLMError):
    """The server answered, but not with a usable reply (not a chat completion, or invalid after repair)."""


class LLMCacheError(LLMError):
    """A cached response no longer validates against its schema."""
