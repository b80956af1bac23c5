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
from server.study.models.base import new_id
from server.study.models.study import Episode, Event, Participant
from server.study.play import (
    EngineCache,
    Unreplayable,
    close_episode,
    next_episode,
    rebuild,
    restart_episode,
)
from server.study.protocol import MAX_KEYDOWNS, PRESS_RESERVE, ErrorCode, ErrorFrame, Outgoing
from server.study.repository import Repository
from server.study.service import TrialSpec, advance

__all__ = ["Records", "apply_refresh_policy", "hand_presses", "resume", "upcoming_trials"]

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


def hand_presses(s: Session, episode: Episode, page: str | None) -> int:
    """The ``presses`` of the state that gives ``episode`` to the page ``page`` (its
    keydown numbers start there), recorded on the episode (inside the caller's unit of
    work, which holds the participant's lock).

    The server is the authority on keydown numbers. Every page numbers its keydowns from
    its state's ``presses`` and never more than :data:`PRESS_RESERVE` past what the
    server confirmed to it (that ``presses``, a ``logged``): so every number another page
    may still log is below the larger of the stored numbers and the ``presses`` last
    handed out, plus the reserve. The same page again (a reconnect) goes on from there;
    any other page (a second tab taking over, a reload: a new page id) starts that far
    past it, above whatever the page before it may still log. A page without an id is
    never the same page again.
    """
    repo = Repository(s)
    base = max(repo.next_press(episode.id), episode.press_base)
    if episode.press_page is not None and (page is None or page != episode.press_page):
        base += PRESS_RESERVE
    base = min(base, MAX_KEYDOWNS)  # the log is full: the page logs no more
    owner = page if page is not None else new_id()
    repo.hand_presses(episode.id, base, owner)
    episode.press_base, episode.press_page = base, owner
    return base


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
