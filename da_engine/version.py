"""Which code produced an artefact: the git commit of the checkout, when there is one."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit() -> str:
    """Short commit hash of the checkout this package runs from; "" outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip()
