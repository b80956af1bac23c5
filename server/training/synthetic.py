"""Fill a study database with simulated participants, as the server would store them.

For the trainer's tests and benchmarks, which need thousands to a million stored steps
without playing them over the network. Each participant plays its real trial plan
(``server.study.service.trial_plan``: practice rounds in ``direct``, then its trials)
with a simulated user of ``population`` through the same :class:`LiveEpisode` and
engine objects as the websocket, under the model version the server would have given
it; rows are written in bulk. Participants are of platform ``bot``.
"""

from __future__ import annotations

import base64
import hashlib
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session, sessionmaker

from server.engine.users import resolve_population
from server.study.config import StudyConfig
from server.study.models.base import new_id, utcnow
from server.study.models.study import Episode, Participant, Step
from server.study.play import EngineCache, episode_totals, model_version_for, new_episode, step_row
from server.study.repository import Repository
from server.study.service import ensure_study, trial_plan

__all__ = ["Filled", "fill_study"]


def _synthetic_id(study_id: str, seed: int, index: int) -> str:
    """A participant id like :func:`new_id`'s (22 URL-safe characters), derived, not drawn."""
    digest = hashlib.sha256(f"assistlab.synthetic\x00{study_id}\x00{seed}\x00{index}".encode())
    return base64.urlsafe_b64encode(digest.digest()[:16]).decode().rstrip("=")


@dataclass(frozen=True)
class Filled:
    participants: int
    episodes: int
    steps: int


def fill_study(
    sessions: sessionmaker[Session],
    study: StudyConfig,
    *,
    participants: int,
    population: str = "stubborn",
    user_params: dict[str, Any] | None = None,
    seed: int = 0,
    condition: str | None = None,
    cache: EngineCache | None = None,
    batch_steps: int = 20_000,
    platform: str = "bot",
) -> Filled:
    """Add ``participants`` simulated, finished participants (status ``submitted``) with
    every episode and step of their plan. ``condition``: everyone's (between-subject);
    default the study's first. Episodes use the versions new episodes would get now.
    ``platform``: theirs (``bot``; a test may make them look like MTurk workers).

    The same ``seed`` into a study with the same number of participants gives the same
    data: a participant's id (which seeds its plan's goals) comes from the study, the
    seed and how many participants the study had before, and its episodes start one
    microsecond apart in trial order. Two fills of one study must not run at once with
    the same seed (their ids would clash)."""
    cls = resolve_population(population)
    cache = cache if cache is not None else EngineCache(study)
    condition = condition if condition is not None else study.conditions[0]
    rng = np.random.default_rng(seed)
    n_episodes = n_steps = 0
    with sessions.begin() as session:
        ensure_study(session, study)
        before = session.scalar(sa.select(sa.func.count()).where(Participant.study_id == study.id))
        repo = Repository(session)
        versions = {
            cond: model_version_for(repo, study.id, cond)
            for cond in ("direct", "timeopt", "prior", "learned")
        }
        mvs = {v: repo.get_model_version(study.id, v) for v in set(versions.values())}
        for mv in mvs.values():
            assert mv is not None
            session.expunge(mv)
    pending_eps: list[dict[str, Any]] = []
    pending_steps: list[dict[str, Any]] = []
    people: list[dict[str, Any]] = []

    def flush() -> None:
        with sessions.begin() as session:
            if people:
                session.execute(sa.insert(Participant), people)
            if pending_eps:
                session.execute(sa.insert(Episode), pending_eps)
            if pending_steps:
                session.execute(sa.insert(Step), pending_steps)
        people.clear()
        pending_eps.clear()
        pending_steps.clear()

    tag = f"{seed}-{new_id()[:6]}"
    for p in range(participants):
        now = utcnow()
        person = Participant(
            id=_synthetic_id(study.id, seed, int(before or 0) + p),
            study_id=study.id,
            platform=platform,
            worker_id=f"synthetic-{tag}-{p}",
            assignment_id=f"synthetic-{tag}-{p}",
            condition=condition,
            status="submitted",
        )
        people.append(
            {
                "id": person.id,
                "study_id": study.id,
                "platform": platform,
                "worker_id": person.worker_id,
                "assignment_id": person.assignment_id,
                "condition": condition,
                "status": "submitted",
                "created_at": now,
                "updated_at": now,
                "submitted_at": now,
            }
        )
        user = cls(**(user_params or {}))
        for spec in trial_plan(study, person, maps=cache.grids):
            version = versions[spec.condition]
            mv = mvs[version]
            assert mv is not None
            episode = new_episode(study, person.id, spec, cache, version)
            live = cache.live(episode, mv)
            user.begin_trial(live.world, spec.goal)
            base = int(rng.integers(2**63))
            records = []
            while not live.done:
                step_rng = np.random.Generator(np.random.PCG64([base, live.t]))
                rec = live.step(int(user.act(live.observation(), step_rng)))
                pending_steps.append(
                    step_row(
                        rec,
                        episode_id=episode.id,
                        seq=rec.t,
                        condition=spec.condition,
                        decision_us=0.0,
                        received_at=now,
                    )
                )
                records.append(rec)
            user.end_trial(reached=live.reached)
            pending_eps.append(
                {
                    "id": episode.id,
                    "participant_id": person.id,
                    "study_id": study.id,
                    "trial_index": spec.index,
                    "attempt": 0,
                    "practice": spec.practice,
                    "condition": spec.condition,
                    "map_name": spec.map_name,
                    "map_digest": episode.map_digest,
                    "goal": spec.goal,
                    "model_version": version,
                    "started_at": now + timedelta(microseconds=spec.index),  # trial order
                    "ended_at": utcnow(),
                    "outcome": "reached" if live.reached else "step_limit",
                    **episode_totals(records),
                }
            )
            n_episodes += 1
            n_steps += len(records)
        if len(pending_steps) >= batch_steps:
            flush()
    flush()
    return Filled(participants, n_episodes, n_steps)
