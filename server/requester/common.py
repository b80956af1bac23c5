"""What the requester commands (``assistlab mturk``, ``assistlab prolific``) share: the
confirmation before real money moves, and printing a plan."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

__all__ = ["confirm", "plan_text", "write_json"]


def confirm(
    what: str,
    *,
    study_id: str,
    yes: bool,
    stdin: IO[str] | None = None,
    stdout: IO[str] | None = None,
) -> str | None:
    """None if the researcher confirmed ``what`` (``--yes``, or typed the study id at
    the prompt of an interactive terminal); otherwise the reason it was refused."""
    if yes:
        return None
    stdin = stdin or sys.stdin
    stdout = stdout or sys.stdout
    if not stdin.isatty():
        return (
            f"{what}, and this shell is not interactive, so nobody can confirm it: add "
            "--yes to go on without asking (after a --dry-run), or run it in a terminal"
        )
    stdout.write(f"{what}. Type the study id ({study_id}) to go on, anything else stops: ")
    stdout.flush()
    answer = stdin.readline().strip()
    if answer != study_id:
        return "not confirmed: nothing was sent"
    return None


def plan_text(plan: dict[str, Any], *, dry_run: bool) -> str:
    """A plan (``Plan.as_dict()``) as the commands print it: one line per action, the
    money, the notes, and what was done."""
    lines = []
    head = "would do" if dry_run else "plan"
    env = plan["environment"]
    actions = plan["actions"]
    lines.append(f"{plan['verb']} ({env}): {head} {len(actions)} action(s)")
    for a in actions:
        rest = ", ".join(f"{k} {_cell(v)}" for k, v in a.items() if k != "action")
        lines.append(f"  {a.get('action')}: {rest}" if rest else f"  {a.get('action')}")
    if plan.get("spend_usd"):
        lines.append(f"new spending against the cap: ${plan['spend_usd']:.2f} (fees included)")
    if plan.get("pays_usd"):
        lines.append(f"money paid out: ${plan['pays_usd']:.2f} (fees included)")
    for note in plan.get("notes", []):
        lines.append(f"note: {note}")
    if dry_run:
        lines.append("dry run: nothing was sent")
    done = plan.get("done", [])
    if done and not dry_run:
        lines.append(f"done: {len(done)}")
        for d in done:
            rest = ", ".join(f"{k} {_cell(v)}" for k, v in d.items() if k != "action")
            lines.append(f"  {d.get('action', 'done')}: {rest}")
    return "\n".join(lines) + "\n"


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, Sequence) and not isinstance(value, str):
        return ",".join(str(v) for v in value)
    return str(value)


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON (raises OSError)."""
    path.write_text(json.dumps(data, indent=1, allow_nan=False, default=str) + "\n")
