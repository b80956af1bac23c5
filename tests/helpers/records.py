"""What a study's SQLite file holds of one worker's trial, read as plain tuples: the
browser tests compare the page's keydown log and its keys with what was stored."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

__all__ = ["keydowns", "rows", "steps"]


def rows(db: Path, sql: str, *args: object) -> list[tuple[Any, ...]]:
    with sqlite3.connect(db) as conn:
        return [tuple(r) for r in conn.execute(sql, args).fetchall()]


def keydowns(db: Path, worker: str, trial: int) -> list[tuple[int, int, str, str | None]]:
    """``(n, key, outcome, reason)`` of the worker's keydown log in trial ``trial``."""
    return rows(
        db,
        "SELECT k.n, k.key, k.outcome, k.reason FROM keydown k JOIN episode e ON"
        " k.episode_id = e.id JOIN participant p ON e.participant_id = p.id"
        " WHERE upper(p.worker_id) = upper(?) AND e.trial_index = ? ORDER BY k.n",
        worker,
        trial,
    )


def steps(db: Path, worker: str, trial: int) -> list[tuple[int, int, int | None]]:
    """``(seq, key, press)`` of the worker's stored steps in trial ``trial``."""
    return rows(
        db,
        "SELECT s.seq, s.key, s.press FROM step s JOIN episode e ON s.episode_id = e.id"
        " JOIN participant p ON e.participant_id = p.id"
        " WHERE upper(p.worker_id) = upper(?) AND e.trial_index = ? ORDER BY s.seq",
        worker,
        trial,
    )
