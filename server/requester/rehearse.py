"""``assistlab rehearse``'s run: a study played through by bots on a real server before
it is posted (docs/rehearse.md). No argparse here: :mod:`server.requester.rehearse_cli`
is the command; the report made from the run's figures is
:mod:`server.requester.rehearse_report`.

:func:`rehearse` does the whole run: a copy of the study file that trains on bots
(``[training] include_bots = true``: bots join as platform ``bot``), a fresh database (an
SQLite file in a temporary directory, or an empty ``--database-url``), ``assistlab serve``
with its embedded trainer (:class:`server.bots.local.ServerProcess`), N bots through the
real protocol (:class:`server.bots.client.Bot`) in waves of ``bots_at_once``, each wave
started once the trainer is idle and the server serves the newest versions, then the
figures read back from the database.

Every failure raises :class:`RehearsalError` with a message meant for the researcher
(and the end of the server's log where the server is the cause), never a traceback.
"""

from __future__ import annotations

import asyncio
import math
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.requester.rehearse_options import RehearsalOptions
from server.requester.rehearse_report import assemble
from server.requester.review_rules import PAID_STATUSES

if TYPE_CHECKING:
    from server.study.config import StudyConfig

__all__ = [
    "RehearsalError",
    "participant_figures",
    "prepare_database",
    "rehearsal_study",
    "rehearse",
]

SERVER_START_SECONDS = 120.0  # the longest wait for the server's /healthz
SERVE_WAIT_SECONDS = 10.0  # the longest wait for the server to serve a new version
LOG_TAIL_CHARS = 3000


class RehearsalError(Exception):
    """A rehearsal that cannot go on: ``str(exc)`` says why for the researcher; ``code``
    is the exit status (2: the request was wrong, 1: the run failed)."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


def rehearsal_study(study: StudyConfig) -> StudyConfig:
    """The study as the rehearsal's server runs it: the same, but training on participants
    of platform ``bot`` (the bots), ``[training] include_bots = true``. Map paths of a
    loaded study are already absolute, so its ``to_toml()`` works from any folder."""
    training = study.training.model_copy(update={"include_bots": True})
    return study.model_copy(update={"training": training})


def server_settings(trainer_poll_s: float) -> dict[str, str]:
    """The rehearsal server's settings: bots press keys as fast as the server answers
    (no key interval, a high frame limit), the trainer and the model watcher look often."""
    return {
        "ASSISTLAB_MIN_KEY_INTERVAL_MS": "0",
        "ASSISTLAB_MAX_FRAMES_PER_SECOND": "1000",
        "ASSISTLAB_TRAINER_POLL_SECONDS": f"{trainer_poll_s:g}",
        "ASSISTLAB_MODEL_POLL_SECONDS": f"{trainer_poll_s:g}",
        "ASSISTLAB_TRAINER": "embedded",
    }


# --- the database ---------------------------------------------------------------------


def prepare_database(url: str, study_id: str) -> str:
    """Make ``url`` ready for a rehearsal of ``study_id`` and say what was done: a
    database without tables is migrated; one that already holds the study's
    participants, episodes or model versions is refused (RehearsalError, code 2): the
    rehearsal's rounds and costs would mix with theirs."""
    import sqlalchemy as sa

    from server.db import make_engine, upgrade
    from server.observability import hide_password, scrub

    shown = hide_password(url)
    engine = None
    try:
        engine = make_engine(url, readonly=True, poolclass=sa.pool.NullPool)
        with engine.connect() as conn:
            tables = set(sa.inspect(conn).get_table_names())
            found: dict[str, int] = {}
            if "alembic_version" in tables:
                for table, what in (
                    ("participant", "participant(s)"),
                    ("episode", "episode(s)"),
                    ("model_version", "model version(s)"),
                ):
                    if table in tables:
                        query = sa.text(f"SELECT count(*) FROM {table} WHERE study_id = :s")
                        n = int(conn.execute(query, {"s": study_id}).scalar_one())
                        if n:
                            found[what] = n
    except sa.exc.SQLAlchemyError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise RehearsalError(
            f"cannot open the database {shown}: {type(exc).__name__}: {scrub(first)}", code=2
        ) from None
    finally:
        if engine is not None:
            engine.dispose()
    if tables and "alembic_version" not in tables:
        raise RehearsalError(
            f"the database {shown} has {len(tables)} table(s) but no assistlab migration "
            "revision: give an empty database (or leave --database-url out for a fresh "
            "SQLite file)",
            code=2,
        )
    if found:
        what = ", ".join(f"{n} {name}" for name, n in found.items())
        raise RehearsalError(
            f"the database {shown} already holds study {study_id!r}: {what}; a rehearsal "
            "needs a database without this study's data (create a new one, or leave "
            "--database-url out for a fresh SQLite file)",
            code=2,
        )
    try:
        upgrade(url)
    except (sa.exc.SQLAlchemyError, OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise RehearsalError(
            f"cannot migrate the database at {shown}: {type(exc).__name__}: {scrub(first)}",
            code=2,
        ) from None
    return "migrated (it had no tables)" if not tables else "empty for this study"


# --- the run ------------------------------------------------------------------------


def _log_tail(path: Path) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no server log)"
    return text[-LOG_TAIL_CHARS:].rstrip() or "(the server's log is empty)"


def _bot_config(url: str, options: RehearsalOptions) -> Any:
    """What every bot of the rehearsal shares (platform ``bot``)."""
    import secrets

    from server.bots.config import BotConfig

    return BotConfig(
        url=url,
        population=options.population,
        seed=options.seed,
        run_id=secrets.token_hex(4),
        platform="bot",
    )


def _play_wave(config: Any, indices: range, at_once: int, deadline: float) -> list[Any]:
    """Play the bots ``indices`` (their numbers fix their dice: ``[seed, index]``), at
    most ``at_once`` at a time, each bounded by the deadline; their BotResults."""
    from dataclasses import replace

    from server.bots.client import Bot

    remaining = max(1.0, deadline - time.monotonic())
    config = replace(config, timeout_s=remaining)

    async def wave() -> list[Any]:
        gate = asyncio.Semaphore(at_once)

        async def one(i: int) -> Any:
            async with gate:
                return await Bot(config, i).run()

        return list(await asyncio.gather(*(one(i) for i in indices)))

    async def bounded() -> list[Any]:
        return await asyncio.wait_for(wave(), timeout=remaining + 5.0)

    try:
        return asyncio.run(bounded())
    except TimeoutError:
        raise RehearsalError(
            "the bots did not finish in the run's time limit (--timeout-minutes)"
        ) from None


def _newest_versions(url: str, study_id: str) -> dict[str, int | None]:
    """The newest accepted ``prior`` and ``learned`` versions: what new episodes get."""
    from server.db import readonly_session
    from server.training.runs import active_versions

    with readonly_session(url) as session:
        return active_versions(session, study_id)


def _wait_until_served(
    log: Path, versions: Mapping[str, int | None], deadline: float, poll_s: float
) -> bool:
    """Wait until the server's log says it serves ``versions`` (the model watcher warms
    a new version, then logs ``serving KIND model version V``), at most
    ``SERVE_WAIT_SECONDS``; whether it did."""
    wanted = [f"serving {k} model version {v} " for k, v in versions.items() if v is not None]
    limit = min(deadline, time.monotonic() + max(SERVE_WAIT_SECONDS, 10 * poll_s))
    while True:
        try:
            text = log.read_text(errors="replace")
        except OSError:
            text = ""
        if all(w in text for w in wanted):
            return True
        if time.monotonic() > limit:
            return False
        time.sleep(min(poll_s, 0.2))


def _wait_for_trainer(
    url: str, study: StudyConfig, bots_ended: datetime, deadline: float, poll_s: float
) -> dict[str, Any]:
    """Wait until the trainer is idle: no run ``requested`` or ``running``, and either
    no fit due or one run begun after the last bot ended has ended (it saw every
    episode: a fit due again would see the same data). The runs by status."""
    import sqlalchemy as sa

    from server.db import Database
    from server.study.models.training import TrainerRun
    from server.training.trainer import Trainer

    db = Database(url)
    trainer = Trainer(db, study)  # only to ask due(), in a read: it is never started
    t0 = time.monotonic()
    try:
        while True:
            with db.read() as session:
                runs = session.execute(
                    sa.select(TrainerRun.status, TrainerRun.started_at).where(
                        TrainerRun.study_id == study.id
                    )
                ).all()
                busy = any(status in ("requested", "running") for status, _ in runs)
                saw_all = any(started is not None and started >= bots_ended for _, started in runs)
                due = None if busy or saw_all else trainer.due(session)
            if not busy and (saw_all or due is None):
                break
            if time.monotonic() > deadline:
                raise RehearsalError(
                    "the trainer was still fitting when the run's time limit "
                    "(--timeout-minutes) passed"
                )
            time.sleep(poll_s)
    finally:
        db.dispose()
    by_status: dict[str, int] = {}
    for status, _ in runs:
        by_status[status] = by_status.get(status, 0) + 1
    return {
        "runs": len(runs),
        "by_status": dict(sorted(by_status.items())),
        "waited_s": round(time.monotonic() - t0, 3),
    }


def participant_figures(session: Any, study: StudyConfig) -> list[dict[str, Any]]:
    """Per participant of the study: status, keys pressed (practice and scored trials,
    every attempt), the scored cost the bonus counts
    (:meth:`Repository.scored_cost`) and the bonus ``[payment]`` gives for it (0 for
    a participant a real study would not pay)."""
    import sqlalchemy as sa

    from server.study.models.study import Episode, Participant
    from server.study.repository import Repository

    repo = Repository(session)
    inputs = dict(
        session.execute(
            sa.select(Episode.participant_id, sa.func.sum(Episode.n_inputs))
            .where(Episode.study_id == study.id)
            .group_by(Episode.participant_id)
        ).all()
    )
    out = []
    participants = session.scalars(
        sa.select(Participant)
        .where(Participant.study_id == study.id)
        .order_by(Participant.created_at, Participant.id)
    )
    for p in participants:
        paid = p.status in PAID_STATUSES
        cost = repo.scored_cost(p.id)
        out.append(
            {
                "participant": p.id,
                "status": p.status,
                "paid": paid,
                "inputs": int(inputs.get(p.id) or 0),
                "scored_cost": cost,
                "bonus_usd": study.payment.bonus_usd(cost) if paid else 0.0,
            }
        )
    return out


def _play_waves(
    base: str,
    url: str,
    study: StudyConfig,
    log: Path,
    options: RehearsalOptions,
    deadline: float,
    say: Callable[[str], None],
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Play the participants in waves of ``bots_at_once``: before each wave, wait until
    the trainer is idle and the server serves the newest versions (a real study's
    trainer fits in seconds while people play for minutes, so each fit is live long
    before the next participants arrive; bots at full speed would outrun it). The bots'
    summary (:func:`server.bots.runner.summarise`, without ``per_bot``) and the
    trainer's runs."""
    from server.bots.runner import summarise
    from server.study.models.base import utcnow

    config = _bot_config(base, options)
    results: list[Any] = []
    played_s = waited_s = 0.0
    served = _newest_versions(url, study.id)
    trainer: dict[str, Any] = {}
    n, k = options.participants, options.bots_at_once
    for first in range(0, n, k):
        t0 = time.monotonic()
        wave = _play_wave(config, range(first, min(n, first + k)), k, deadline)
        played_s += time.monotonic() - t0
        results += wave
        bad = [r for r in wave if not r.completed or r.lost_steps]
        if bad:
            samples = (
                "\n  ".join(f"{r.worker_id}: {e}" for r in bad for e in r.errors[:2])
                or "(no error recorded)"
            )
            raise RehearsalError(
                f"the bots failed: {len(bad)} of the wave's {len(wave)} did not complete "
                f"or lost steps:\n  {samples}\nthe end of the server's log:\n{_log_tail(log)}"
            )
        t0 = time.monotonic()
        trainer = _wait_for_trainer(url, study, utcnow(), deadline, options.trainer_poll_s)
        newest = _newest_versions(url, study.id)
        if newest != served and first + k < n:
            if not _wait_until_served(log, newest, deadline, options.trainer_poll_s):
                say(f"the server did not report serving {newest} in time; going on")
            served = newest
        waited_s += time.monotonic() - t0
        serving = ", ".join(f"{kind} v{v}" for kind, v in newest.items() if v is not None)
        say(
            f"{len(results)} of {n} participants played; trainer: {trainer['runs']} run(s); "
            f"newest versions: {serving or 'none'}"
        )
    summary = summarise(results, played_s)
    summary.pop("per_bot")
    summary.update(
        run_id=config.run_id,
        population=options.population,
        concurrency=k,
        seed=options.seed,
        waves=math.ceil(n / k),
        waited_for_trainer_s=round(waited_s, 3),
    )
    trainer["waited_s"] = round(waited_s, 3)
    return summary, trainer


def rehearse(
    study: StudyConfig,
    options: RehearsalOptions,
    *,
    say: Callable[[str], None] = lambda line: None,
) -> dict[str, Any]:
    """Rehearse ``study`` (validated, as :func:`server.study.config.load_study` returns
    it) as ``options`` say; the report (:func:`assemble`). ``say`` gets a line at each
    stage. RehearsalError for anything that stops it."""
    from sqlalchemy.exc import SQLAlchemyError

    from server.bots.local import ServerProcess
    from server.db import readonly_session
    from server.observability import hide_password

    t_start = time.monotonic()
    deadline = t_start + options.timeout_s
    copy = rehearsal_study(study)
    work = Path(tempfile.mkdtemp(prefix="assistlab-rehearse-"))
    log = work / "server.log"
    try:
        study_file = work / "study.toml"
        study_file.write_text(copy.to_toml(), encoding="utf-8")
        database: dict[str, Any]
        if options.database_url is not None:
            url = options.database_url
            database = {"url": hide_password(url), "fresh": False, "kept": True}
        else:
            file = (options.keep_database or work / "rehearsal.db").resolve()
            url = f"sqlite:///{file}"
            kept = options.keep_database is not None
            shown = url if kept else "sqlite (a temporary file, deleted at the end)"
            database = {"url": shown, "fresh": True, "kept": kept}
        database["prepared"] = prepare_database(url, copy.id)
        server = ServerProcess(
            study_file,
            url,
            log,
            settings=server_settings(options.trainer_poll_s),
            timeout_s=min(SERVER_START_SECONDS, max(1.0, deadline - time.monotonic())),
        )
        say(f"starting the server on {database['url']}")
        try:
            try:
                base = server.start()
            except RuntimeError as exc:
                raise RehearsalError(f"the server did not start: {exc}") from None
            say(
                f"playing {options.participants} bot(s) of population {options.population} "
                f"against {base}, in waves of {options.bots_at_once}; before each wave the "
                "trainer finishes its fits and the server serves the newest version"
            )
            bots, trainer = _play_waves(base, url, copy, log, options, deadline, say)
        finally:
            server.stop()
        try:
            with readonly_session(url) as session:
                from server.admin.results import study_results

                results = study_results(session, copy, include_bots=True)
                people = participant_figures(session, copy)
        except SQLAlchemyError as exc:
            raise RehearsalError(
                f"cannot read the rehearsal's results: {type(exc).__name__}: "
                f"{str(exc).splitlines()[0]}"
            ) from None
        return assemble(
            study,
            options,
            results=results,
            people=people,
            bots=bots,
            trainer=trainer,
            database=database,
            seconds=time.monotonic() - t_start,
        )
    except RehearsalError:
        raise
    except Exception as exc:  # anything else still ends in one message, with the log
        raise RehearsalError(
            f"the rehearsal failed: {type(exc).__name__}: {exc}\n"
            f"the end of the server's log:\n{_log_tail(log)}"
        ) from exc
    finally:
        shutil.rmtree(work, ignore_errors=True)


# --- the figures (pure) -------------------------------------------------------------
