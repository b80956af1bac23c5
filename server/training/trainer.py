"""The live trainer: decides when a fit is due, takes the study's lease, runs the fit
off the event loop, and stores what it found (docs/trainer.md).

One :meth:`Trainer.tick` is one look at the study:

1. a short write transaction: is a fit due (a manual request, ``every_episodes`` new
   learned episodes, ``every_minutes`` passed)? If so, take the lease (free or expired)
   and mark the run ``running``; a run left ``running`` by a trainer whose lease expired
   is marked ``failed`` first;
2. the fit (:func:`fit_job`): reads the data in one read-only transaction, lets the
   database go, fits. It runs in a child process (``executor="process"``: the embedded
   trainer of ``assistlab serve``, so that no keypress waits for the GIL) or a thread
   (``assistlab trainer``, a process of its own). The lease is renewed meanwhile;
3. a short write transaction stores the versions and the run, *if the lease is still
   this run's* (a fencing check: a trainer that lost its lease while it fitted stores
   nothing), and frees the lease. On PostgreSQL it then notifies the app processes.

A trainer killed at any point loses only its fit: the lease frees itself at its expiry
and the next trainer marks the run ``failed``.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import socket
import threading
import time
import traceback
from dataclasses import dataclass, replace
from datetime import timedelta
from typing import Any

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db import Database, make_engine, session_factory
from server.observability import TRAINER_RUNS
from server.plugins import load_plugins
from server.study.attention import abandon_stale
from server.study.claims import notify_claim
from server.study.config import StudyConfig
from server.study.models.base import utcnow
from server.study.models.training import ModelVersion, TrainerLease, TrainerRun
from server.study.prior import prior_version
from server.study.repository import Repository
from server.training.data import count_learned, read_training_data
from server.training.fit import FitOutcome, fit_iteration, outcome_metrics
from server.training.runs import NOTIFY_CHANNEL, request_fit
from server.version import code_version

__all__ = ["Due", "Trainer", "fit_job"]

logger = logging.getLogger(__name__)


def fit_job(database_url: str, study_json: dict[str, Any]) -> FitOutcome:
    """Read the study's data in one read-only transaction, let the database go, fit.
    Runs in a child process or a thread: takes and returns only plain, picklable data."""
    load_plugins()  # a spawned child starts with none, and version 0 may name a plug-in
    study = StudyConfig.model_validate(study_json)
    engine = make_engine(database_url, readonly=True, poolclass=sa.pool.NullPool)
    try:
        with session_factory(engine)() as session, session.begin():
            # Before the first query, which fixes the snapshot: an episode that ended
            # after this is not in it (and counts as new for the next fit).
            read_at = utcnow()
            data = read_training_data(session, study, include_bots=study.training.include_bots)
    finally:
        engine.dispose()
    return replace(fit_iteration(data, study), data_read_at=read_at)


STALE_SWEEP_SECONDS = 60.0  # how often the scheduler looks for stale participants
FIT_NICE = 10  # the fit's priority below the app's: on a busy core keypresses come first


def _fit_child() -> None:
    """Pool initializer of the fit's child process (already at the trainer thread's
    nice, inherited at spawn): it dies when its parent does (Linux), so a killed server
    leaves no orphan fitting (the fencing check would refuse its result anyway)."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: an orphaned fit is still refused by the fencing check


@dataclass(frozen=True)
class Due:
    """Why a fit is due now: the trigger, and the requested run to use (manual)."""

    trigger: str
    run_id: int | None = None


class Trainer:
    """The study's trainer; see the module's docstring. ``holder`` names this process in
    the lease and the runs (``host:pid`` by default)."""

    def __init__(
        self,
        db: Database,
        study: StudyConfig,
        *,
        executor: str = "thread",
        lease_seconds: float = 30.0,
        poll_seconds: float = 2.0,
        holder: str | None = None,
    ) -> None:
        if executor not in ("thread", "process"):
            raise ValueError(f"executor must be 'thread' or 'process', got {executor!r}")
        # Every write (the lease, its renewals, the runs, the versions, the sweep) is a
        # unit of work of ``db``: on SQLite it waits for the process's WriteLock like
        # every other writer of the process. The fit's own read (fit_job) opens a
        # read-only engine of its own, in the child process. The caller owns ``db``.
        self.db = db
        self.study = study
        self.executor_kind = executor
        self.lease_seconds = lease_seconds
        self.poll_seconds = poll_seconds
        self.holder = holder or f"{socket.gethostname()}:{os.getpid()}"
        self._pool: cf.Executor | None = None
        # held to start a fit and by stop() to take the pool: no fit starts after stop()
        self._pool_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- lifecycle ----------------------------------------------------------------

    def _executor(self) -> cf.Executor:
        if self._pool is None:
            if self.executor_kind == "process":
                self._pool = cf.ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_fit_child,
                )
            else:
                self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fit")
        return self._pool

    def start(self) -> None:
        """Run :meth:`serve_forever` in a daemon thread (the embedded trainer)."""
        self._thread = threading.Thread(target=self._background, name="trainer", daemon=True)
        self._thread.start()

    def _background(self) -> None:
        # Linux keeps a nice value per thread and a spawned process inherits its
        # creator's: lowering this thread's priority before the pool exists (the child
        # is spawned from here, at the first fit) puts the fit child, from its first
        # import on, below the app's keypresses. Set in the child's initializer instead,
        # it came after the child's start-up (the app's imports, about a second of CPU),
        # which competed with the keypresses at full priority.
        try:
            os.nice(FIT_NICE)
        except OSError:
            pass  # not permitted here: the fits run at the app's priority
        self.serve_forever()

    def stop(self) -> None:
        self._stop.set()
        with self._pool_lock:
            # A fit starting now (its lease just taken) sees the stop; one started
            # before is in this pool and ended here, so the trainer thread ends too.
            pool = self._pool
        if pool is not None:
            if isinstance(pool, cf.ProcessPoolExecutor):
                # A fit in progress is only lost work (its run is marked failed, its
                # lease freed); end the child now and join it, so that its queues'
                # semaphores are released.
                for child in list(getattr(pool, "_processes", {}).values()):
                    child.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
        if self._thread is not None:
            self._thread.join(timeout=5)

    def serve_forever(self) -> None:
        last_sweep = float("-inf")
        while not self._stop.is_set():
            if time.monotonic() - last_sweep >= STALE_SWEEP_SECONDS:
                last_sweep = time.monotonic()
                try:
                    self.sweep_stale()
                except Exception:
                    logger.exception("trainer: the sweep of stale participants failed")
            try:
                self.tick()
            except Exception:  # a database that is away: log, wait, try again
                logger.exception("trainer tick failed")
            self._stop.wait(self.poll_seconds)

    def sweep_stale(self) -> list[str]:
        """Mark the study's stale participants ``abandoned`` (study file:
        ``stale_after_minutes``), freeing their condition slots; returns their ids."""
        with self.db.write() as session:
            ids = abandon_stale(session, self.study)
            for participant_id in ids:  # a socket still open somewhere stores no more
                notify_claim(session, participant_id)
        if ids:
            logger.info("trainer: %d stale participants marked abandoned", len(ids))
        return ids

    # --- one look ---------------------------------------------------------------------

    def due(self, session: Session) -> Due | None:
        """Whether a fit is due now, and why."""
        tr = self.study.training
        requested = session.scalars(
            sa.select(TrainerRun.id)
            .where(TrainerRun.study_id == self.study.id, TrainerRun.status == "requested")
            .order_by(TrainerRun.id)
            .limit(1)
        ).first()
        if requested is not None:
            return Due("manual", int(requested))
        if not tr.enabled:
            return None
        last = session.scalars(
            sa.select(TrainerRun)
            .where(
                TrainerRun.study_id == self.study.id,
                TrainerRun.status.in_(("accepted", "rejected")),
            )
            .order_by(TrainerRun.id.desc())
            .limit(1)
        ).first()
        # New: ended after the last stored fit began to read (whatever counted then: a
        # changed include_bots does not skew the count).
        since = (last.data_read_at or last.started_at) if last is not None else None
        new = count_learned(session, self.study, tr.include_bots, ended_after=since)[0]
        steps = count_learned(session, self.study, tr.include_bots)[1]
        if new <= 0 or steps < tr.min_steps:
            return None
        if tr.every_episodes is not None and new >= tr.every_episodes:
            return Due("episodes")
        if tr.every_minutes is not None:
            ended = last.ended_at if last is not None and last.ended_at else None
            if ended is None or utcnow() - ended >= timedelta(minutes=tr.every_minutes):
                return Due("minutes")
        return None

    def tick(self) -> TrainerRun | None:
        """Look once; fit if due. Returns the run it ended (None if nothing was due or
        another trainer holds the lease)."""
        run_id = self._begin()
        if run_id is None:
            return None
        return self._run(run_id)

    def run_now(self, requested_by: str = "cli") -> TrainerRun | None:
        """A manual fit at once (``assistlab trainer --once``): request, then tick."""
        with self.db.write() as session:
            request_fit(session, self.study.id, requested_by=requested_by)
        return self.tick()

    def _begin(self) -> int | None:
        """Take the lease and open the run, in one transaction; None if not due or not
        ours to take."""
        try:
            with self.db.write() as session:
                due = self.due(session)
                if due is None:
                    return None
                lease = self._take_lease(session)
                if lease is None:
                    return None
                now = utcnow()
                if due.run_id is not None:
                    run = session.get(TrainerRun, due.run_id)
                    assert run is not None
                else:
                    run = TrainerRun(study_id=self.study.id, trigger=due.trigger, requested_at=now)
                    session.add(run)
                run.status, run.holder, run.started_at = "running", self.holder, now
                session.flush()
                lease.run_id = run.id
                return int(run.id)
        except IntegrityError:  # two trainers inserted the lease row at once: next tick
            return None

    def _take_lease(self, session: Session) -> TrainerLease | None:
        now = utcnow()
        lease = session.get(
            TrainerLease, self.study.id, with_for_update={"key_share": True}, populate_existing=True
        )
        if lease is None:
            lease = TrainerLease(study_id=self.study.id)
            session.add(lease)
        elif lease.holder is not None and lease.expires_at is not None and lease.expires_at > now:
            return None  # another trainer is fitting
        if lease.holder is not None and lease.run_id is not None:
            # Its holder died (the lease expired unrenewed): its run can never finish.
            dead = session.get(TrainerRun, lease.run_id)
            if dead is not None and dead.status == "running":
                dead.status, dead.ended_at = "failed", now
                dead.reason = (
                    f"the trainer {dead.holder} stopped mid-fit (its lease expired at "
                    f"{lease.expires_at:%Y-%m-%d %H:%M:%S} UTC); nothing was stored"
                )
        lease.holder, lease.acquired_at = self.holder, now
        lease.expires_at = now + timedelta(seconds=self.lease_seconds)
        session.flush()
        return lease

    def _renew(self, run_id: int) -> bool:
        with self.db.write() as session:
            query = (
                sa.update(TrainerLease)
                .where(
                    TrainerLease.study_id == self.study.id,
                    TrainerLease.holder == self.holder,
                    TrainerLease.run_id == run_id,
                )
                .values(expires_at=utcnow() + timedelta(seconds=self.lease_seconds))
            )
            result = session.execute(query)
            return isinstance(result, sa.CursorResult) and result.rowcount == 1

    def _run(self, run_id: int) -> TrainerRun:
        with self._pool_lock:
            # Checked under the lock stop() takes the pool with: a pool made after it
            # had looked would fit on (its child and this thread outliving the app, and
            # the thread using the app's database after the app disposed of it).
            stopped = self._stop.is_set()
            if not stopped:
                future = self._executor().submit(
                    fit_job, self.db.url, self.study.model_dump(mode="json")
                )
        if stopped:
            why = "the trainer was stopped before the fit began (the process shut down)"
            return self._finish(run_id, None, RuntimeError(why))
        while True:
            try:
                outcome = future.result(timeout=self.lease_seconds / 3)
                error = None
                break
            except cf.TimeoutError:
                if not self._renew(run_id):
                    logger.warning("trainer run %s lost its lease while fitting", run_id)
            except Exception as exc:  # the fit failed (or the server stops): record why
                outcome, error = None, exc
                if self._stop.is_set():
                    error = RuntimeError("the trainer was stopped mid-fit (the process shut down)")
                break
        return self._finish(run_id, outcome, error)

    def _finish(
        self, run_id: int, outcome: FitOutcome | None, error: BaseException | None
    ) -> TrainerRun:
        with self.db.write() as session:
            run = session.get(TrainerRun, run_id, populate_existing=True)
            assert run is not None
            lease = session.get(
                TrainerLease,
                self.study.id,
                with_for_update={"key_share": True},
                populate_existing=True,
            )
            ours = lease is not None and lease.holder == self.holder and lease.run_id == run_id
            now = utcnow()
            run.ended_at = now
            if not ours:
                run.status = "failed"
                run.reason = (
                    "the lease expired while fitting (another trainer took over); nothing stored"
                )
            elif error is not None:
                run.status = "failed"
                run.reason = f"{type(error).__name__}: {error}"
                run.log = "".join(traceback.format_exception(error))[-4000:]
            else:
                assert outcome is not None
                self._store(session, run, outcome)
            if ours and lease is not None:
                lease.holder, lease.run_id, lease.expires_at = None, None, None
            session.flush()
            session.expunge(run)
        if run.status == "accepted":
            self._notify()
        logger.info("trainer run %s %s: %s", run.id, run.status, run.reason)
        TRAINER_RUNS.labels(outcome=run.status).inc()
        return run

    def _store(self, session: Session, run: TrainerRun, outcome: FitOutcome) -> None:
        repo = Repository(session)
        repo.lock_study(self.study.id)  # version numbers are taken one at a time
        now = utcnow()
        run.n_steps, run.n_episodes = outcome.n_steps, outcome.n_episodes
        run.fit_seconds = outcome.fit_seconds
        run.data_read_at = outcome.data_read_at
        run.log = "\n".join(outcome.log)
        p = outcome.prior
        prior = p.params
        active_prior = repo.latest_model_version(self.study.id, "prior")
        if p.new:
            mv = repo.add_model_version(
                prior_version(
                    self.study.id,
                    p,
                    features=list(outcome.features),
                    memory=outcome.memory,
                    parent_version=active_prior,
                    reason="prior refit on the direct and practice steps",
                    note=f"prior p_me refit by trainer run {run.id} on {p.n_steps} direct steps",
                    now=now,
                    fit_seconds=outcome.fit_seconds,
                )
            )
            run.prior_version = mv.version
        if outcome.theta is None:
            run.status = "skipped" if run.prior_version is None else "accepted"
            run.reason = outcome.reason + (
                f"; prior refit stored as version {run.prior_version}"
                if run.prior_version is not None
                else ""
            )
            return
        active_learned = repo.latest_model_version(self.study.id, "learned")
        parent = active_learned if active_learned is not None else active_prior
        rounds = session.scalar(
            sa.select(sa.func.count()).where(
                ModelVersion.study_id == self.study.id,
                ModelVersion.kind == "learned",
                ModelVersion.status == "accepted",
            )
        )
        mv = repo.add_model_version(
            ModelVersion(
                study_id=self.study.id,
                kind="learned",
                features=list(outcome.features),
                memory=outcome.memory,
                theta=list(outcome.theta),
                lambda_=outcome.lambda_ or 0.0,
                prior=prior,
                n_steps=outcome.n_steps,
                n_episodes=outcome.n_episodes,
                train_nll=outcome.train_nll,
                heldout_nll=outcome.heldout_nll,
                heldout_nll_active=outcome.heldout_nll_active,
                heldout_steps=outcome.heldout_steps,
                status="accepted" if outcome.accepted else "rejected",
                reason=outcome.reason,
                parent_version=parent,
                dagger_round=int(rounds or 0) + 1 if outcome.accepted else None,
                fit_seconds=outcome.fit_seconds,
                code_version=code_version(),
                metrics=outcome_metrics(outcome),
                created_at=now,
                activated_at=now if outcome.accepted else None,
                note=f"DAgger iteration by trainer run {run.id}",
            )
        )
        run.model_version = mv.version
        run.status = "accepted" if outcome.accepted else "rejected"
        run.reason = outcome.reason

    def _notify(self) -> None:
        """Wake every app process's model watcher at once (PostgreSQL; SQLite polls)."""
        if self.db.is_sqlite:
            return
        try:
            with self.db.write() as session:
                session.execute(
                    sa.text("SELECT pg_notify(:c, :s)"), {"c": NOTIFY_CHANNEL, "s": self.study.id}
                )
        except sa.exc.SQLAlchemyError:
            logger.exception("could not notify the app processes (they poll anyway)")
