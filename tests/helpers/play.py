"""Playing an episode straight into the database, for tests that need stored steps
without a socket: the server's own path is the game and the keypress writer
(server/study/game.py, server/study/writer.py); this helper stores the same rows
(:func:`server.study.play.step_row`) one key at a time."""

from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter_ns

from sqlalchemy.orm import Session

from server.engine import LiveEpisode, StepRecord
from server.study.models.study import Episode
from server.study.play import close_episode, step_row
from server.study.repository import Repository


@dataclass(frozen=True)
class Played:
    """One applied key: the engine's record and whether it was new to the database."""

    record: StepRecord
    stored: bool
    decision_us: float


def play_key(
    session: Session,
    episode: Episode,
    live: LiveEpisode,
    *,
    seq: int,
    key: int,
    client_ms: float | None,
) -> Played:
    """Apply ``key`` as step ``seq`` and store it (idempotent on (episode, seq))."""
    t0 = perf_counter_ns()
    rec = live.step(key)
    decision_us = (perf_counter_ns() - t0) / 1e3
    row = step_row(
        rec,
        episode_id=episode.id,
        seq=seq,
        condition=episode.condition,
        decision_us=decision_us,
        client_ms=client_ms,
    )
    result = Repository(session).insert_steps(episode.id, [row])
    return Played(rec, bool(result.inserted), decision_us)


def finish(session: Session, episode: Episode, *, reached: bool) -> Episode:
    """Close a finished episode: its outcome and the totals of its stored steps."""
    return close_episode(session, episode, "reached" if reached else "step_limit")
