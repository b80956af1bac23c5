"""What ``assistlab rehearse`` is asked to do (docs/rehearse.md): :class:`RehearsalOptions`
and its defaults, which the command's parser (:mod:`server.requester.rehearse_cli`), the
run (:mod:`server.requester.rehearse`) and the report
(:mod:`server.requester.rehearse_report`) share."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from server.requester.cost import Platform

__all__ = [
    "DEFAULT_BOTS_AT_ONCE",
    "DEFAULT_OVERHEAD_MINUTES",
    "DEFAULT_SECONDS_PER_KEY",
    "DEFAULT_TIMEOUT_MINUTES",
    "DEFAULT_TRAINER_POLL_SECONDS",
    "PLATFORMS",
    "RehearsalOptions",
]

DEFAULT_BOTS_AT_ONCE = 6
DEFAULT_SECONDS_PER_KEY = 0.6  # docs/rehearse.md says why
DEFAULT_OVERHEAD_MINUTES = 3.0  # consent, instructions, the survey, the screens between trials
DEFAULT_TIMEOUT_MINUTES = 30.0
DEFAULT_TRAINER_POLL_SECONDS = 0.5
PLATFORMS: tuple[Platform, ...] = ("mturk", "prolific")


@dataclass(frozen=True)
class RehearsalOptions:
    """What ``assistlab rehearse``'s options set (docs/rehearse.md)."""

    participants: int
    population: str
    bots_at_once: int = DEFAULT_BOTS_AT_ONCE
    seed: int = 0
    concurrency: int | None = None  # None: the study's [mturk] assignments
    seconds_per_key: float = DEFAULT_SECONDS_PER_KEY
    overhead_minutes: float = DEFAULT_OVERHEAD_MINUTES
    platforms: tuple[Platform, ...] = PLATFORMS
    database_url: str | None = None  # None: a fresh SQLite file
    keep_database: Path | None = None  # the fresh SQLite file here, kept
    timeout_s: float = DEFAULT_TIMEOUT_MINUTES * 60
    trainer_poll_s: float = DEFAULT_TRAINER_POLL_SECONDS
