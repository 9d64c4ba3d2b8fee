"""Prompt templates and the rule-based stub's concept knowledge (package data).

Templates live in `templates/<name>.v<N>.md`. A file holds one or more chat messages, each started by a
line `# system` or `# user`; `{placeholder}` marks a variable (a lower-case identifier in braces, so the
JSON examples in a template need no escaping). A new wording is a new file with the next version
number: the version is part of every LLM cache key, so old campaigns stay reproducible.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

TEMPLATES_DIR = Path(__file__).with_name("templates")
KNOWLEDGE_PATH = Path(__file__).with_name("concepts.json")

# The questions the campaign orchestrator asks; `repair` and `prompt_only` are the client's own.
TASKS = ("source_concepts", "target_concepts", "substitute", "name_cluster")

ROLES = ("system", "user", "assistant")
_NAME = re.compile(r"^[a-z_]+$")
_FILE_NAME = re.compile(r"^(?P<name>[a-z_]+)\.v(?P<version>\d+)\.md$")
_PLACEHOLDER = re.compile(r"\{([a-z_][a-z0-9_]*)\}")
_ROLE_LINE = re.compile(r"^# (" + "|".join(ROLES) + r")\s*$", re.MULTILINE)


@dataclass(frozen=True)
class PromptTemplate:
    name: str
    version: int
    text: str

    @property
    def placeholders(self) -> frozenset[str]:
        return frozenset(_PLACEHOLDER.findall(self.text))

    def render(self, variables: Mapping[str, object]) -> list[dict[str, str]]:
        """Chat messages with every placeholder filled; sequences render as JSON arrays."""
        missing = sorted(self.placeholders - variables.keys())
        if missing:
            raise ValueError(
                f"variables for template {self.name!r} v{self.version} lack {missing}; "
                f"it needs {sorted(self.placeholders)}"
            )

        def fill(match: re.Match[str]) -> str:
            return _as_text(variables[match.group(1)])

        parts = _ROLE_LINE.split(self.text)
        # split() with one capture group gives [preamble, role, body, role, body, ...].
        if parts[0].strip():
            raise ValueError(
                f"template {self.name!r} v{self.version} has text before its first '# role' line"
            )
        return [
            {"role": role, "content": _PLACEHOLDER.sub(fill, body).strip()}
            for role, body in zip(parts[1::2], parts[2::2], strict=True)
        ]


def _as_text(value: object) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, Sequence):
        # A JSON array keeps items with commas apart and reads unambiguously to a model.
        return json.dumps(list(value), ensure_ascii=False)
    return str(value)


def versions(name: str) -> list[int]:
    """Every version of template `name` on disk, ascending."""
    found = []
    for path in TEMPLATES_DIR.glob(f"{name}.v*.md"):
        match = _FILE_NAME.match(path.name)
        if match and match.group("name") == name:
            found.append(int(match.group("version")))
    return sorted(found)


def available() -> list[str]:
    """Names of all templates on disk."""
    return sorted({m.group("name") for p in TEMPLATES_DIR.glob("*.md") if (m := _FILE_NAME.match(p.name))})


def load(name: str, version: int | None = None) -> PromptTemplate:
    """Template `name` at `version` (None: the newest)."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"template name must be lower-case letters and '_', got name={name!r}")
    if version is not None and (isinstance(version, bool) or not isinstance(version, int)):
        raise ValueError(f"template version must be a positive int or None, got version={version!r}")
    found = versions(name)
    if not found:
        raise ValueError(f"unknown prompt template name={name!r}; available: {available()}")
    if version is None:
        version = found[-1]
    elif version not in found:
        raise ValueError(f"template {name!r} has no version={version!r}; available versions: {found}")
    text = (TEMPLATES_DIR / f"{name}.v{version}.md").read_text(encoding="utf-8")
    return PromptTemplate(name=name, version=version, text=text)


@lru_cache(maxsize=1)
def target_purposes() -> dict[str, str]:
    """Kinds of target concepts one may ask for (`target_concepts(purpose=...)`) -> their prompt wording."""
    knowledge = json.loads(KNOWLEDGE_PATH.read_text(encoding="utf-8"))
    return {name: entry["description"] for name, entry in knowledge["targets"].items()}
