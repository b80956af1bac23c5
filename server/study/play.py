"""Playing trials: the engine on one side, the database on the other (no web code).

An episode in progress is a :class:`~server.engine.LiveEpisode`. It is never the source
of truth: the stored steps are. Any process rebuilds it by replaying the stored keys
(the engine is deterministic given the keys and the model version), which is how a
reconnect that lands on another app process resumes at the same state. What it knows
of the participant from before the episode, its :class:`UnseenRate` (how often the
participant's keys are chosen before a switch is in view), is read back from the
stored keys of the participant's earlier trials in the same way
(:func:`participant_rate`).
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from datetime import datetime
from typing import Any, Protocol

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.engine import (
    INPUT_NAMES,
    Assistant,
    FeatureSet,
    LiveEpisode,
    StepRecord,
    UserModel,
    World,
    WorldConfig,
    count_fights,
    soft_values,
)
from server.engine.explore import Exploration
from server.engine.maps import GridMap
from server.engine.screen import KeyTiming, UnseenRate, observe_key
from server.engine.world import SWITCH
from server.study.config import StudyConfig
from server.study.models.base import new_id, utcnow
from server.study.models.study import Episode, Participant
from server.study.models.training import ModelVersion
from server.study.protocol import Inputs
from server.study.repository import Repository
from server.study.service import TrialSpec, trial_plan

__all__ = [
    "EngineCache",
    "Unreplayable",
    "close_episode",
    "episode_totals",
    "model_version_for",
    "model_version_of",
    "new_episode",
    "next_episode",
    "participant_rate",
    "rebuild",
    "restart_episode",
    "served_version",
    "step_row",
]


class EngineCache:
    """Per-process engine objects: one World per map, one UserModel per (map, model
    version), one Assistant per (map, condition, version). Built on first use; their
    caches warm up across participants, which is what keeps a keypress in microseconds."""

    def __init__(self, study: StudyConfig) -> None:
        self.study = study
        self._grids: dict[str, GridMap] = study.grid_maps()
        self._worlds: dict[str, World] = {}
        self._models: dict[tuple[str, int], UserModel] = {}
        self._assistants: dict[tuple[str, str, int], Assistant] = {}
        self._lock = threading.Lock()  # websocket handlers run in a thread pool
        # The model versions this process serves to new episodes ({"prior": v, "learned":
        # v}), set by the hot-swap watcher (server/training/hotswap.py); None: ask the
        # database for the newest accepted ones.
        self.served: Callable[[], dict[str, int | None] | None] = lambda: None
        # model_version rows read (they never change) and participants' trial plans
        # (a function of the study and the participant): a trial's end reads neither
        self.versions_read: dict[tuple[str, int], ModelVersion] = {}
        self._plans: OrderedDict[str, list[TrialSpec]] = OrderedDict()

    def plan(self, participant: Participant) -> list[TrialSpec]:
        """:func:`trial_plan` of ``participant``, remembered (at most 10,000 of them)."""
        key = f"{participant.id}\x00{participant.condition}"
        with self._lock:
            found = self._plans.get(key)
            if found is not None:
                self._plans.move_to_end(key)
                return found
        made = trial_plan(self.study, participant, maps=self._grids)
        with self._lock:
            self._plans[key] = made
            while len(self._plans) > 10_000:
                self._plans.popitem(last=False)
        return made

    @property
    def grids(self) -> dict[str, GridMap]:
        return self._grids

    def world(self, map_name: str) -> World:
        with self._lock:
            w = self._worlds.get(map_name)
            if w is None:
                w = World(self._grids[map_name], WorldConfig(max_steps=self.study.max_steps))
                self._worlds[map_name] = w
            return w

    def model(self, map_name: str, mv: ModelVersion) -> UserModel:
        key = (map_name, mv.version)
        with self._lock:
            m = self._models.get(key)
        if m is None:
            world = self.world(map_name)
            prior = soft_values(
                world,
                beta=float(mv.prior["beta"]),
                w_time=float(mv.prior["w_time"]),
                w_input=float(mv.prior["w_input"]),
            )
            m = UserModel(
                world,
                prior,
                features=FeatureSet(names=tuple(mv.features), memory=mv.memory),
                theta=np.asarray(mv.theta, dtype=float),
                version=mv.version,
            )
            with self._lock:
                m = self._models.setdefault(key, m)
        return m

    def assistant(self, map_name: str, condition: str, mv: ModelVersion) -> Assistant:
        key = (map_name, condition, mv.version)
        with self._lock:
            a = self._assistants.get(key)
        if a is None:
            model = self.model(map_name, mv)
            a = Assistant(self.world(map_name), condition, model=model, horizon=self.study.horizon)
            with self._lock:
                a = self._assistants.setdefault(key, a)
        return a

    def versions(self) -> set[int]:
        """The model versions this cache holds objects for."""
        with self._lock:
            return {v for _, v in self._models} | {v for _, _, v in self._assistants}

    def forget(self, keep: set[int]) -> None:
        """Drop the models and assistants of every version not in ``keep`` (their tables
        take megabytes per map). An episode still running on a dropped version gets them
        rebuilt on its next key, as after a restart."""
        with self._lock:
            self._models = {k: m for k, m in self._models.items() if k[1] in keep}
            self._assistants = {k: a for k, a in self._assistants.items() if k[2] in keep}

    def live(
        self, episode: Episode, mv: ModelVersion, *, unseen_rate: UnseenRate | None = None
    ) -> LiveEpisode:
        """A fresh LiveEpisode for ``episode`` (no keys applied). ``unseen_rate``: the
        participant's so far (:func:`participant_rate`, or the rate of the episode the
        participant just ended); None: a fresh one, as for a first trial."""
        model = self.model(episode.map_name, mv)
        assistant = self.assistant(episode.map_name, episode.condition, mv)
        world = self.world(episode.map_name)
        training = self.study.training
        explorer = None
        if episode.condition == "learned" and training.explore_budget > 0:
            # the episode's id seeds the dice: a replay on any process makes the same choices
            seed = int.from_bytes(hashlib.sha256(episode.id.encode()).digest()[:8], "big")
            spec = Exploration(training.explore_budget, training.explore_rate)
            explorer = spec.for_episode(world, seed)
        return LiveEpisode(
            world,
            episode.goal,
            assistant,
            model,
            # the policy the episode began with (NULL: before the option, every key applied)
            typed_ahead=episode.typed_ahead or "apply",
            reaction_ms=reaction_of(episode.reaction_ms),
            unseen_rate=unseen_rate,
            explorer=explorer,
            predict=bool(episode.planned_steps),
        )


def reaction_of(stored: float | None) -> float:
    """The reaction time an episode's LiveEpisode assumes: its ``reaction_ms`` (NULL:
    before the option, 250 ms)."""
    return float(stored) if stored is not None else 250.0


def model_version_of(
    repo: Repository, episode: Episode, cache: EngineCache | None = None
) -> ModelVersion:
    """The model version ``episode`` started with (LookupError if it is missing). A
    version's row never changes once stored, so ``cache`` keeps the ones it has read."""
    key = (episode.study_id, episode.model_version or 0)
    mv = cache.versions_read.get(key) if cache is not None else None
    if mv is None:
        mv = repo.get_model_version(*key)
        if mv is None:
            raise LookupError(f"study {key[0]} has no model version {key[1]}")
        if cache is not None:
            repo.session.expunge(mv)  # readable, never reloaded: the row is immutable
            cache.versions_read[key] = mv
    return mv


def model_version_for(
    repo: Repository,
    study_id: str,
    condition: str,
    served: dict[str, int | None] | None = None,
) -> int:
    """The model version a new episode of ``condition`` uses: ``learned`` the newest
    accepted learned version (the newest prior until the first is fitted); every other
    condition the newest accepted prior p_me (version 0 until practice data refit it).
    The goal belief, logged in every condition, uses the same model. ``served``: the
    versions this process has warmed and serves (the hot-swap watcher's), used instead
    of the database's newest when given."""
    from_memory = served_version(condition, served)
    if from_memory is not None:
        return from_memory
    prior = repo.latest_model_version(study_id, "prior")
    if prior is None:
        raise LookupError(f"study {study_id} has no prior model version (ensure_study)")
    if condition == "learned":
        learned = repo.latest_model_version(study_id, "learned")
        return prior if learned is None else learned
    return prior


def served_version(condition: str, served: dict[str, int | None] | None) -> int | None:
    """:func:`model_version_for` from the versions this process serves, with no
    database (None: the process serves none yet)."""
    if served is None or served.get("prior") is None:
        return None
    learned = served.get("learned")
    if condition == "learned" and learned is not None:
        return learned
    return served["prior"]


def new_episode(
    study: StudyConfig, participant_id: str, spec: TrialSpec, cache: EngineCache, version: int
) -> Episode:
    """The (not yet stored) episode of ``spec``'s trial, first attempt."""
    return Episode(
        id=new_id(),
        participant_id=participant_id,
        study_id=study.id,
        trial_index=spec.index,
        attempt=0,
        practice=spec.practice,
        condition=spec.condition,
        map_name=spec.map_name,
        map_digest=cache.grids[spec.map_name].digest(),
        goal=spec.goal,
        model_version=version,
        typed_ahead=study.typed_ahead,
        reaction_ms=study.reaction_ms,
        planned_steps=study.planned_steps,
        started_at=utcnow(),
        outcome="running",
    )


def next_episode(
    session: Session, study: StudyConfig, participant: Participant, cache: EngineCache
) -> Episode | None:
    """The participant's running episode, else a new one for the next trial of the plan;
    None when every trial is done; the model version is :func:`model_version_for`'s."""
    repo = Repository(session)
    running = repo.open_episode(participant.id)
    if running is not None:
        return running
    # A restarted attempt does not count as played: its trial has a newer attempt.
    played = {e.trial_index for e in repo.list_episodes(participant.id) if e.outcome != "restarted"}
    for spec in cache.plan(participant):
        if spec.index in played:
            continue
        version = model_version_for(repo, study.id, spec.condition, cache.served())
        new = new_episode(study, participant.id, spec, cache, version)
        try:
            with session.begin_nested():  # another socket of the same participant may race
                return repo.insert_episode(new)
        except IntegrityError:  # it created this trial's episode first: use that one
            return repo.open_episode(participant.id)
    return None


class Unreplayable(RuntimeError):
    """An episode's stored keys do not replay to their stored states (the engine or the
    model changed under a running episode)."""


def rebuild(
    session: Session, episode: Episode, cache: EngineCache
) -> tuple[LiveEpisode, dict[int, StepRecord]]:
    """The episode's LiveEpisode with every stored key replayed, and the engine's record
    of each stored key by seq (empty: none stored). :class:`Unreplayable` if a stored
    step does not replay to the same state."""
    repo = Repository(session)
    rate = participant_rate(session, episode)
    live = cache.live(episode, model_version_of(repo, episode, cache), unseen_rate=rate)
    records: dict[int, StepRecord] = {}
    for step in repo.list_steps(episode.id):
        rec = live.step(step.key, timing=stored_timing(step))
        if rec.state_after != step.state_after or rec.action != step.action:
            raise Unreplayable(f"episode {episode.id} step {step.seq} does not replay")
        records[step.seq] = rec
    return live, records


def participant_rate(session: Session, episode: Episode) -> UnseenRate:
    """The participant's :class:`UnseenRate` as ``episode`` begins: every key of its
    earlier episodes of the study (every trial and attempt before this one, practice
    included, in trial order) told to a fresh rate as each LiveEpisode told its own
    (:func:`~server.engine.screen.observe_key`, from the stored display facts, as
    :func:`rebuild` replays them, and the episode's reaction time).

    So a participant's rate carries across its trials, as in ``assistlab simulate``,
    and is the same in every process and on every rebuild: it is a function of stored
    keys only, and the game hands the next trial the rate of the one that just ended,
    which is the same (docs/users.md, "Timing").

    Bounded: the rule starts afresh with every episode, so the latest earlier episodes
    that hold the rate's whole window (of decision keys, and of decision keys with an
    interval) give what all of them give. It reads the latest :data:`FIRST_LOOK`
    episodes (:meth:`Repository.decision_keys_before`, at most twice the window of rows)
    and looks four times as far back only while the window is not full and there are
    more."""
    rate = UnseenRate()
    repo = Repository(session)
    latest, total = FIRST_LOOK, None
    while True:
        rows = repo.decision_keys_before(episode, rate.window, latest=latest)
        decisions = sum(1 for r in rows if r.back <= rate.window)
        timed = sum(1 for r in rows if r.timed and r.back_timed <= rate.window)
        if decisions >= rate.window and timed >= rate.window:
            break
        total = repo.count_episodes_before(episode) if total is None else total
        if latest >= total:
            break
        latest *= 4
    for row in rows:
        before = None
        if row.prev_key is not None:
            before = (int(row.prev_key), row.prev_action == SWITCH, row.prev_press)
        observe_key(rate, int(row.key), stored_timing(row), before, reaction_of(row.reaction_ms))
    return rate


#: the earlier episodes :func:`participant_rate` reads first: a trial holds some 10 to
#: 50 decision keys, so two hold the window of 30 but for short trials (whose steps
#: cost little to read four times as far back)
FIRST_LOOK = 2


class StoredFacts(Protocol):
    """The display facts a stored key carries: a ``step`` row, or a query's row of
    its columns."""

    client_time_ms: float | None
    prev_shown_ms: float | None
    queued: int | None
    prev_rtt_ms: float | None


def stored_timing(step: StoredFacts) -> KeyTiming:
    """What the page said of a stored key, as its first application read it (a replay
    must make the same decisions)."""
    return KeyTiming(
        press_ms=step.client_time_ms,
        shown_prev_ms=step.prev_shown_ms,
        queued=step.queued,
        rtt_prev_ms=step.prev_rtt_ms,
    )


def step_row(
    rec: StepRecord,
    *,
    episode_id: str,
    seq: int,
    condition: str,
    decision_us: float,
    client_ms: float | None = None,
    press: int | None = None,
    seen: int | None = None,
    queued: int | None = None,
    prev_shown_ms: float | None = None,
    prev_rtt_ms: float | None = None,
    received_at: datetime | None = None,
) -> dict[str, Any]:
    """The ``step`` row of one applied key, every column but ``id``: the one place a
    step row is shaped, for the game and the synthetic filler alike. ``seen``,
    ``queued``, ``prev_shown_ms`` and ``prev_rtt_ms`` are the key frame's display facts
    (docs/protocol.md), stored with the row itself (None: the client did not say). Without
    ``received_at`` the row leaves it out: the keypress writer stamps it with its batch's
    time (a row stored otherwise gets the column's default, now)."""
    # NULL, not the engine's zeros, where nothing was compared: under ``direct``, and on
    # the key that reached the goal (no decision follows it).
    compared = condition != "direct" and not rec.reached
    return {
        "seq": seq,
        "t": rec.t,
        "state_before": rec.state,
        "key": rec.input,
        "effect": rec.effect,
        "state_input": rec.state_input,
        "action": rec.action,
        "state_after": rec.state_after,
        "belief": rec.belief.tolist(),  # Python floats, as float(b) for each gives
        "q_keep": rec.q[0] if compared else None,
        "q_switch": rec.q[1] if compared else None,
        "cost": rec.cost,
        "time": rec.time,
        "decision_us": decision_us,
        "episode_id": episode_id,
        "client_time_ms": client_ms,
        "press": press,
        "seen": seen,
        "queued": queued,
        "prev_shown_ms": prev_shown_ms,
        "prev_rtt_ms": prev_rtt_ms,
    } | ({} if received_at is None else {"received_at": received_at})


def keydown_rows(frame: Inputs) -> list[dict[str, Any]]:
    """The ``keydown`` rows of an ``inputs`` frame (or ``POST /api/inputs`` body), every
    column but ``id`` and ``received_at``: the one place a keydown row is shaped."""
    return [
        {
            "episode_id": frame.episode,
            "n": frame.first + i,
            "key": INPUT_NAMES.index(k.key),
            "repeat": k.repeat,
            "outcome": k.outcome,
            "reason": k.reason,
            "client_time_ms": k.client_ms,
            "seen": k.seen,
        }
        for i, k in enumerate(frame.keys)
    ]


def close_episode(session: Session, episode: Episode, outcome: str) -> Episode:
    """End ``episode`` with ``outcome`` and the totals of its stored steps (also for an
    attempt cut short by a reload: its totals cover the keys it got)."""
    steps = Repository(session).list_steps(episode.id)
    totals = trial_totals(
        [s.key for s in steps],
        [s.action for s in steps],
        [s.cost for s in steps],
        [s.time for s in steps],
    )
    episode.outcome = outcome
    episode.ended_at = utcnow()
    for column, value in totals.items():
        setattr(episode, column, value)
    session.flush()
    return episode


def trial_totals(
    inputs: Sequence[int], actions: Sequence[int], costs: Sequence[float], times: Sequence[float]
) -> dict[str, Any]:
    """An ended episode's totals (its ``episode`` columns) from its keys in order: the one
    place they are computed, from stored steps (:func:`close_episode`) or from the
    engine's records (:func:`episode_totals`)."""
    acts = np.array(actions, dtype=np.intp)
    return {
        "n_steps": len(inputs),
        "n_inputs": len(inputs),
        "user_cost": float(sum(costs)),
        "total_time": float(sum(times)),
        "n_switches": int(np.sum(acts == 1)),
        "n_fights": count_fights(np.array(inputs, dtype=np.intp), acts),
    }


def episode_totals(records: Sequence[StepRecord]) -> dict[str, Any]:
    """An ended episode's totals from the engine's records of its keys, in order (the
    game uses this so that a trial's end costs one UPDATE, with its last key)."""
    return trial_totals(
        [r.input for r in records],
        [r.action for r in records],
        [r.cost for r in records],
        [r.time for r in records],
    )


def restart_episode(session: Session, episode: Episode) -> Episode:
    """``refresh_policy = "restart_trial"``: keep ``episode`` as a ``restarted`` attempt
    and open the next attempt of the same trial (same map, goal, condition and model
    version), from the map's start."""
    close_episode(session, episode, "restarted")
    again = Episode(
        participant_id=episode.participant_id,
        study_id=episode.study_id,
        trial_index=episode.trial_index,
        attempt=episode.attempt + 1,
        practice=episode.practice,
        condition=episode.condition,
        map_name=episode.map_name,
        map_digest=episode.map_digest,
        goal=episode.goal,
        model_version=episode.model_version,
        typed_ahead=episode.typed_ahead,
        reaction_ms=episode.reaction_ms,
        planned_steps=episode.planned_steps,
    )
    return Repository(session).insert_episode(again)
