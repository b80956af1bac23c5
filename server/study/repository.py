"""Every query of the study app (STYLE.md: queries live in a repository).

:class:`Repository` wraps one SQLAlchemy ``Session`` and never commits: the caller's
unit of work (the route's session dependency, a test) commits or rolls back once.
Idempotent writes use ``INSERT ... ON CONFLICT``, spelled per dialect (SQLite and
PostgreSQL both support it and ``RETURNING``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from server.engine.world import WorldConfig
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.study import (
    Episode,
    Event,
    Keydown,
    Participant,
    Step,
    Study,
    SurveyAnswer,
)
from server.study.models.training import ModelVersion

__all__ = ["ENDED_EARLY", "Repository", "StepInsert"]

# Participants who left before finishing: they do not hold a condition slot.
ENDED_EARLY = ("returned", "abandoned", "screened_out")
# Row locks are FOR NO KEY UPDATE on PostgreSQL: they serialise the writers that take
# them, but not a foreign-key check (KEY SHARE) of a child row being inserted. A plain
# FOR UPDATE on the study row deadlocked a re-join (study locked, then the participant
# updated) against a socket's hello (participant locked, then an episode inserted, whose
# foreign key needs KEY SHARE on the study).
_NO_KEY = {"key_share": True}


@dataclass(frozen=True)
class StepInsert:
    """What :meth:`Repository.insert_steps` did: new and already-stored sequence numbers."""

    inserted: tuple[int, ...]
    duplicates: tuple[int, ...]


class Repository:
    """The study app's queries over one session."""

    def __init__(self, session: Session) -> None:
        self.session = session

    def _insert(self, table: type[Any]) -> Any:
        """The dialect's INSERT, which has ``on_conflict_do_nothing`` / ``_do_update``."""
        name = self.session.get_bind().dialect.name
        if name == "postgresql":
            return postgresql.insert(table)
        if name == "sqlite":
            return sqlite.insert(table)
        raise NotImplementedError(f"no upsert for the {name} dialect")

    # --- studies ----------------------------------------------------------------------

    def get_study(self, study_id: str) -> Study | None:
        return self.session.get(Study, study_id)

    def insert_study(self, config: StudyConfig) -> Study:
        """The study row and its model version 0: the prior (theta = 0 over the study's
        features, so p_kl is p_me at the world's own weights). Version 0 fixes the
        features and memory of every version the trainer fits after it."""
        now = utcnow()
        study = Study(
            id=config.id, name=config.name, config=config.model_dump(mode="json"), created_at=now
        )
        self.session.add(study)
        self.session.flush()  # no relationship(): the parent row goes first
        world = WorldConfig()
        features = config.feature_set()
        self.session.add(
            ModelVersion(
                study_id=config.id,
                version=0,
                features=list(features.names),
                memory=features.memory,
                theta=[0.0] * features.size,
                lambda_=0.0,
                prior={"beta": 1.0, "w_time": world.w_time, "w_input": world.w_input},
                n_steps=0,
                status="accepted",
                dagger_round=0,
                created_at=now,
                activated_at=now,
                note="prior",
            )
        )
        self.session.flush()
        return study

    def get_model_version(self, study_id: str, version: int) -> ModelVersion | None:
        return self.session.get(ModelVersion, (study_id, version))

    # --- participants -----------------------------------------------------------------

    def latest_model_version(
        self, study_id: str, kind: str | None = None, *, accepted_only: bool = True
    ) -> int | None:
        """The newest model version of the study (of ``kind``, if given; only ``accepted``
        ones unless ``accepted_only`` is false); None if none."""
        query = sa.select(sa.func.max(ModelVersion.version)).where(
            ModelVersion.study_id == study_id
        )
        if kind is not None:
            query = query.where(ModelVersion.kind == kind)
        if accepted_only:
            query = query.where(ModelVersion.status == "accepted")
        latest = self.session.scalar(query)
        return None if latest is None else int(latest)

    def list_model_versions(self, study_id: str) -> Sequence[ModelVersion]:
        query = (
            sa.select(ModelVersion)
            .where(ModelVersion.study_id == study_id)
            .order_by(ModelVersion.version)
        )
        return self.session.scalars(query).all()

    def add_model_version(self, mv: ModelVersion) -> ModelVersion:
        """Store ``mv`` as the study's next version (its ``version`` is set here). Call
        under :meth:`lock_study`, so that two fits never take the same number."""
        latest = self.latest_model_version(mv.study_id, accepted_only=False)
        mv.version = 0 if latest is None else latest + 1
        self.session.add(mv)
        self.session.flush()
        return mv

    def lock_study(self, study_id: str) -> Study | None:
        """The study's row, locked until the transaction ends (``FOR NO KEY UPDATE`` on
        PostgreSQL; SQLite's ``BEGIN IMMEDIATE`` serialises writers already), so that
        allocations count the conditions and insert one at a time."""
        return self.session.get(Study, study_id, with_for_update=_NO_KEY, populate_existing=True)

    def get_participant(self, participant_id: str) -> Participant | None:
        return self.session.get(Participant, participant_id)

    def lock_participant(self, participant_id: str) -> Participant | None:
        """The participant's row, fresh from the database and locked until the
        transaction ends (``SELECT ... FOR NO KEY UPDATE`` on PostgreSQL; SQLite's ``BEGIN
        IMMEDIATE`` already serialises writers). Everything a game socket writes goes
        through this lock, so one participant's sockets never interleave."""
        return self.session.get(
            Participant, participant_id, with_for_update=_NO_KEY, populate_existing=True
        )

    def find_attempt(self, study_id: str, worker_id: str, assignment_id: str) -> Participant | None:
        """The participant of ``worker_id`` under ``assignment_id`` in the study."""
        query = sa.select(Participant).where(
            Participant.study_id == study_id,
            Participant.worker_id == worker_id,
            Participant.assignment_id == assignment_id,
        )
        return self.session.scalars(query).one_or_none()

    def attempts_of(self, worker_id: str, study_ids: Iterable[str]) -> list[Participant]:
        """Every participant of ``worker_id`` in ``study_ids``, earliest first."""
        ids = list(study_ids)
        query = (
            sa.select(Participant)
            .where(Participant.worker_id == worker_id, Participant.study_id.in_(ids))
            .order_by(Participant.created_at, Participant.id)
        )
        return list(self.session.scalars(query))

    def count_by_condition(self, study_id: str) -> dict[str, int]:
        """Participants per stored ``condition`` value, not counting those who left early."""
        query = (
            sa.select(Participant.condition, sa.func.count())
            .where(
                Participant.study_id == study_id,
                Participant.status.not_in(ENDED_EARLY),
                Participant.condition.is_not(None),
            )
            .group_by(Participant.condition)
        )
        return {str(condition): int(n) for condition, n in self.session.execute(query).all()}

    def insert_participant(self, participant: Participant) -> bool:
        """Add ``participant`` in a savepoint; False (and nothing added) if the worker
        already has a row in the study (a concurrent allocation won the race)."""
        try:
            with self.session.begin_nested():
                self.session.add(participant)
        except sa.exc.IntegrityError:
            return False
        return True

    def set_token_hash(self, participant: Participant, digest: str) -> None:
        participant.token_hash = digest
        self.session.flush()

    def update_status(
        self,
        participant: Participant,
        *,
        from_status: str,
        to_status: str,
        timestamps: Mapping[str, datetime] | None = None,
    ) -> bool:
        """Compare-and-set the status (and ``*_at`` columns); False if the row was no
        longer in ``from_status`` (another process moved it first)."""
        query = (
            sa.update(Participant)
            .where(Participant.id == participant.id, Participant.status == from_status)
            .values(status=to_status, **dict(timestamps or {}))
            .execution_options(synchronize_session=False)
        )
        result = self.session.execute(query)
        moved = isinstance(result, sa.CursorResult) and result.rowcount == 1
        self.session.refresh(participant)
        return moved

    # --- episodes, steps, events, survey ------------------------------------------------

    def insert_episode(self, episode: Episode) -> Episode:
        self.session.add(episode)
        self.session.flush()
        return episode

    def open_episode(self, participant_id: str) -> Episode | None:
        """The participant's running episode (the latest, should there be several)."""
        query = (
            sa.select(Episode)
            .where(Episode.participant_id == participant_id, Episode.outcome == "running")
            .order_by(Episode.trial_index.desc(), Episode.attempt.desc())
            .limit(1)
        )
        return self.session.scalars(query).first()

    def list_episodes(self, participant_id: str) -> Sequence[Episode]:
        query = (
            sa.select(Episode)
            .where(Episode.participant_id == participant_id)
            .order_by(Episode.trial_index, Episode.attempt)
        )
        return self.session.scalars(query).all()

    def insert_steps(self, episode_id: str, steps: Sequence[Mapping[str, Any]]) -> StepInsert:
        """Insert step rows (column -> value, without ``episode_id``); a ``seq`` already
        stored, or repeated in ``steps``, is skipped and reported as a duplicate."""
        rows: dict[int, dict[str, Any]] = {}
        repeated: list[int] = []
        for step in steps:
            seq = int(step["seq"])
            if seq in rows:
                repeated.append(seq)
            else:
                rows[seq] = {**step, "episode_id": episode_id}
        if not rows:
            return StepInsert(inserted=(), duplicates=tuple(repeated))
        query = (
            self._insert(Step)
            .values(list(rows.values()))
            .on_conflict_do_nothing(index_elements=["episode_id", "seq"])
            .returning(Step.seq)
        )
        inserted = set(self.session.scalars(query))
        stored = tuple(s for s in rows if s in inserted)
        duplicates = tuple(s for s in rows if s not in inserted) + tuple(repeated)
        return StepInsert(inserted=stored, duplicates=duplicates)

    def list_steps(self, episode_id: str) -> Sequence[Step]:
        query = sa.select(Step).where(Step.episode_id == episode_id).order_by(Step.seq)
        return self.session.scalars(query).all()

    def decision_keys_before(
        self, episode: Episode, window: int, *, latest: int
    ) -> Sequence[sa.Row[Any]]:
        """The participant's decision keys of the ``latest`` of its episodes of this
        study before ``episode`` (earlier trials and attempts), in trial order: those an
        :class:`~server.engine.screen.UnseenRate` of ``window`` keys still holds after
        them all (:func:`server.study.play.participant_rate`).

        A decision key is one whose key differs from the step before in its episode
        (every episode's first one is); its interval is known (``timed`` 1) when both
        presses are and are in order. The latest ``window`` decision keys (``back``
        counts them from the latest, 1 up) and the latest ``window`` with a known
        interval (``back_timed``) are what such a rate keeps: at most ``2 * window``
        rows, in one query that reads the steps of those episodes only. Each row also
        has ``trial_index``, ``attempt``, ``seq``, ``key``, the key frame's stored
        display facts (``client_time_ms``, ``prev_shown_ms``, ``queued``,
        ``prev_rtt_ms``), the episode's ``reaction_ms``, and the step before's
        ``prev_key``, ``prev_action`` and ``prev_press`` (NULL for an episode's first
        key)."""
        ids = (
            sa.select(Episode.id)
            .where(self._before(episode))
            .order_by(Episode.trial_index.desc(), Episode.attempt.desc())
            .limit(latest)
        )
        by_seq: dict[str, Any] = {"partition_by": Step.episode_id, "order_by": Step.seq}
        keyed = (
            sa.select(
                Episode.trial_index,
                Episode.attempt,
                Episode.reaction_ms,
                Step.seq,
                Step.key,
                Step.client_time_ms,
                Step.prev_shown_ms,
                Step.queued,
                Step.prev_rtt_ms,
                sa.func.lag(Step.key).over(**by_seq).label("prev_key"),
                sa.func.lag(Step.action).over(**by_seq).label("prev_action"),
                sa.func.lag(Step.client_time_ms).over(**by_seq).label("prev_press"),
            )
            .join(Episode, Episode.id == Step.episode_id)
            .where(Step.episode_id.in_(ids))
            .subquery()
        )
        k = keyed.c
        timed = sa.case(
            (
                sa.and_(
                    k.client_time_ms.is_not(None),
                    k.prev_press.is_not(None),
                    k.client_time_ms >= k.prev_press,
                ),
                1,
            ),
            else_=0,
        )
        order = (k.trial_index.desc(), k.attempt.desc(), k.seq.desc())
        decisions = (
            sa.select(
                keyed,
                timed.label("timed"),
                sa.func.row_number().over(order_by=order).label("back"),
                sa.func.row_number().over(partition_by=timed, order_by=order).label("back_timed"),
            )
            .where(sa.or_(k.prev_key.is_(None), k.key != k.prev_key))
            .subquery()
        )
        d = decisions.c
        kept = sa.or_(d.back <= window, sa.and_(d.timed == 1, d.back_timed <= window))
        query = sa.select(decisions).where(kept).order_by(d.trial_index, d.attempt, d.seq)
        return self.session.execute(query).all()

    def count_episodes_before(self, episode: Episode) -> int:
        """How many episodes of the participant in this study come before ``episode``."""
        query = sa.select(sa.func.count()).select_from(Episode).where(self._before(episode))
        return int(self.session.scalar(query) or 0)

    @staticmethod
    def _before(episode: Episode) -> sa.ColumnElement[bool]:
        """The participant's episodes of the study before ``episode`` (trial, attempt)."""
        return sa.and_(
            Episode.participant_id == episode.participant_id,
            Episode.study_id == episode.study_id,
            sa.or_(
                Episode.trial_index < episode.trial_index,
                sa.and_(
                    Episode.trial_index == episode.trial_index,
                    Episode.attempt < episode.attempt,
                ),
            ),
        )

    def last_seq(self, episode_id: str) -> int:
        """The highest stored ``seq`` of the episode (-1: none)."""
        query = sa.select(sa.func.max(Step.seq)).where(Step.episode_id == episode_id)
        value = self.session.scalar(query)
        return -1 if value is None else int(value)

    def next_press(self, episode_id: str) -> int:
        """The next keydown number of the episode's input log: one past the highest
        stored keydown or step ``press`` (0: none)."""
        logged = sa.select(sa.func.max(Keydown.n)).where(Keydown.episode_id == episode_id)
        pressed = sa.select(sa.func.max(Step.press)).where(Step.episode_id == episode_id)
        values = [self.session.scalar(logged), self.session.scalar(pressed)]
        return max([-1] + [int(v) for v in values if v is not None]) + 1

    def hand_presses(self, episode_id: str, base: int, page: str) -> None:
        """Record that the page ``page`` plays the episode from keydown number ``base``."""
        query = sa.update(Episode).where(Episode.id == episode_id)
        self.session.execute(query.values(press_base=base, press_page=page))

    def insert_keydowns(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Store keydowns of the input log; one stored already (same episode and ``n``) is
        kept as it was."""
        if not rows:
            return
        now = utcnow()
        query = (
            self._insert(Keydown)
            .values([{**row, "received_at": now} for row in rows])
            .on_conflict_do_nothing(index_elements=["episode_id", "n"])
        )
        self.session.execute(query)

    def scored_cost(self, participant_id: str) -> float:
        """The user cost of the participant's ended scored trials (the bonus counts it;
        a restarted or abandoned attempt is not counted)."""
        query = sa.select(sa.func.sum(Episode.user_cost)).where(
            Episode.participant_id == participant_id,
            Episode.practice.is_(False),
            Episode.outcome.in_(("reached", "step_limit")),
        )
        return float(self.session.scalar(query) or 0.0)

    def comprehension_attempts(self, participant_id: str) -> list[dict[str, object]]:
        """The payloads of the participant's controls-check answers, oldest first."""
        query = (
            sa.select(Event.payload)
            .where(Event.participant_id == participant_id, Event.kind == "comprehension")
            .order_by(Event.id)
        )
        return [dict(p) for p in self.session.scalars(query)]

    def count_steps(self, episode_id: str) -> int:
        query = sa.select(sa.func.count()).select_from(Step).where(Step.episode_id == episode_id)
        return int(self.session.scalar(query) or 0)

    def insert_event(self, event: Event) -> Event:
        self.session.add(event)
        self.session.flush()
        return event

    def upsert_survey_answers(self, participant_id: str, answers: Mapping[str, str]) -> None:
        """Store each item's answer; answering an item again replaces the value."""
        if not answers:
            return
        rows = [
            {"participant_id": participant_id, "item": item, "value": value}
            for item, value in answers.items()
        ]
        insert = self._insert(SurveyAnswer).values(rows)
        query = insert.on_conflict_do_update(
            index_elements=["participant_id", "item"], set_={"value": insert.excluded.value}
        )
        self.session.execute(query)

    def survey_answers(self, participant_id: str) -> dict[str, str]:
        query = sa.select(SurveyAnswer.item, SurveyAnswer.value).where(
            SurveyAnswer.participant_id == participant_id
        )
        return {item: value for item, value in self.session.execute(query).all()}
