"""Which code made a record: the package version and, from a git checkout, the commit.

One owner for what model versions (``model_version.code_version``) and exports
(``manifest.json``) record, so an analysis can tell which code produced them.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from server import __version__

__all__ = ["code_version", "git_commit"]

ROOT = Path(__file__).resolve().parent.parent


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """HEAD's full commit when the code runs from a git checkout (a ``.git`` beside
    ``server/``) and git answers; None for an installed package."""
    if not (ROOT / ".git").exists():
        return None
    try:
        done = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return (done.stdout.strip() or None) if done.returncode == 0 else None


def code_version() -> str:
    """``assistlab <version>``, with `` (<12 characters of the commit>)`` from a checkout."""
    commit = git_commit()
    return f"assistlab {__version__}" + (f" ({commit[:12]})" if commit else "")
