"""The resume path: which episode a socket plays after a hello, rebuilt from the database.

A hello (or a resync) asks :func:`resume` for the participant's running episode, else the
next trial of the plan, with every stored key replayed through the engine
(:func:`server.study.play.rebuild`). A reload in the middle of a trial applies the study
file's ``refresh_policy`` first (:func:`apply_refresh_policy`); an episode whose stored
keys no longer replay (the map or the model changed under it) is ended as
``unreplayable`` and the next one opens. Everything here runs inside the caller's unit
of work and never commits.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from server.engine import LiveEpisode, StepRecord
from server.study.config import StudyConfig
from server.study.models.study import Episode, Event, Participant
from server.study.play import (
    EngineCache,
    Unreplayable,
    close_episode,
    next_episode,
    rebuild,
    restart_episode,
)
from server.study.protocol import ErrorCode, ErrorFrame, Outgoing
from server.study.repository import Repository
from server.study.service import TrialSpec, advance

__all__ = ["Records", "apply_refresh_policy", "resume", "upcoming_trials"]

Records = dict[int, StepRecord]  # seq -> the engine's record of an applied key


def resume(
    s: Session,
    study: StudyConfig,
    cache: EngineCache,
    participant: Participant,
    *,
    reload: bool,
) -> tuple[Episode | None, LiveEpisode | None, Records, list[Outgoing]]:
    """The episode to play, rebuilt: the running one or the next trial's (None: all
    played; the participant is then completed). A reload applies the refresh policy;
    an episode that does not replay is ended as ``unreplayable``."""
    notes: list[Outgoing] = []
    first = True
    while True:
        episode = next_episode(s, study, participant, cache)
        if episode is None:
            if participant.status == "started":
                advance(s, participant, "completed")
            return None, None, {}, notes
        if first and reload and study.refresh_policy != "resume":
            again = apply_refresh_policy(s, study, participant, episode)
            if again is None:
                return None, None, {}, notes  # excluded
            episode = again
        first = False
        try:
            live, records = rebuild(s, episode, cache)
        except Unreplayable as exc:
            close_episode(s, episode, "unreplayable")
            Repository(s).insert_event(
                Event(
                    participant_id=participant.id,
                    episode_id=episode.id,
                    kind="unreplayable",
                    payload={"reason": str(exc)},
                )
            )
            notes.append(
                ErrorFrame(
                    code=ErrorCode.UNREPLAYABLE,
                    message="this trial could not be resumed after a change to the "
                    "study; it was ended and the next one starts",
                    episode=episode.id,
                )
            )
            continue
        s.expunge(episode)  # readable after the unit of work, never reloaded
        return episode, live, records, notes


def upcoming_trials(
    s: Session, cache: EngineCache, participant: Participant, episode: Episode | None
) -> list[TrialSpec]:
    """The trials of the plan not played yet, after ``episode`` (none once done)."""
    if episode is None:
        return []
    played = {
        e.trial_index
        for e in Repository(s).list_episodes(participant.id)
        if e.outcome != "restarted"  # a restarted attempt's trial has a newer one
    }
    played.add(episode.trial_index)
    return [spec for spec in cache.plan(participant) if spec.index not in played]


def apply_refresh_policy(
    s: Session, study: StudyConfig, participant: Participant, episode: Episode
) -> Episode | None:
    """A reload in the middle of ``episode``: ``restart_trial`` keeps it as a
    ``restarted`` attempt and opens the next; ``exclude`` ends the participant's part
    (a practice round is restarted instead: it is not data) and returns None."""
    repo = Repository(s)
    n_steps = repo.last_seq(episode.id) + 1
    if n_steps == 0:
        return episode  # nothing played yet: nothing to restart
    if study.refresh_policy == "restart_trial" or episode.practice:
        again = restart_episode(s, episode)
        repo.insert_event(
            Event(
                participant_id=participant.id,
                episode_id=episode.id,
                kind="restart",
                payload={"steps": n_steps, "attempt": again.attempt, "next_episode": again.id},
            )
        )
        return again
    close_episode(s, episode, "excluded")
    advance(s, participant, "abandoned")
    participant.live_socket = None
    repo.insert_event(
        Event(
            participant_id=participant.id,
            episode_id=episode.id,
            kind="exclude",
            payload={"steps": n_steps, "reason": "reload during a trial"},
        )
    )
    return None
