"""The composition root: what one assistlab process holds while it runs, wired in one place.

A :class:`Runtime` is made from the settings and the study; :meth:`Runtime.open` opens
its database and starts the background jobs the process is for, :meth:`Runtime.close`
stops them (the keypress writer last but one, so that it stores what is pending) and
closes the database. It is the only place these parts are put together:

- ``jobs="app"``: an app process (``create_app``'s lifespan, under ``assistlab serve``):
  the study's row and prior, the model watcher (hot swap), the keypress writer, the
  claim watch, the game and, unless ``settings.trainer`` is ``off``, the embedded
  trainer (its fits in a child process, so a keypress never waits for the GIL);
- ``jobs="trainer"``: ``assistlab trainer``, the trainer as a process of its own (fits
  in a thread: the process does nothing else); not started, the command starts it or
  runs one fit;
- ``jobs="database"``: a command that only reads or writes the database.

``app.state`` holds only the runtime: routes reach the database through
``server/deps.py`` (:meth:`Database.write`, one unit of work; :meth:`Database.read`, a
read that never takes SQLite's write lock), the game socket through :attr:`game`.
Nothing below this module imports it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Protocol

from server.config import Settings
from server.db import Database, current_revision_of, ping
from server.health import HealthCheck
from server.study.claims import Sockets
from server.study.config import StudyConfig
from server.study.game import Game
from server.study.play import EngineCache
from server.study.service import ensure_study
from server.study.writer import StepWriter
from server.training.hotswap import ActiveModels
from server.training.trainer import Trainer

if TYPE_CHECKING:
    from fastapi.templating import Jinja2Templates

    from server.security import JoinLimiter

__all__ = ["Jobs", "Runtime"]

Jobs = Literal["app", "trainer", "database"]


class _Job(Protocol):
    def stop(self) -> None: ...


@dataclass
class Runtime:
    """One process: its settings and study, its per-process engine objects, and once
    opened its database, game and background jobs. The web parts (templates, the join
    limiter) are set by ``create_app`` and stay None elsewhere."""

    settings: Settings
    study: StudyConfig
    engines: EngineCache = field(init=False)
    db: Database | None = None
    game: Game | None = None
    models: ActiveModels | None = None
    trainer: Trainer | None = None
    health: HealthCheck = field(default_factory=HealthCheck)
    templates: Jinja2Templates | None = None
    join_limiter: JoinLimiter | None = None
    _jobs: list[_Job] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self.engines = EngineCache(self.study)

    def database(self) -> Database:
        """The database; RuntimeError before :meth:`open`. After :meth:`close` it is
        still there, disposed: a read of what the process stored opens a connection of
        its own and closes it when done."""
        if self.db is None:
            raise RuntimeError("the app has not started: its database is not open")
        return self.db

    def open(self, jobs: Jobs = "app") -> None:
        """Open the database and start what ``jobs`` names (see the module's docstring).

        Migrations are not run here: with several app processes they would race, so
        ``assistlab serve`` runs them once before. An app process on a database that is
        not migrated opens without the game (``/healthz`` says so)."""
        settings, study = self.settings, self.study
        db = self.db = Database(settings.database_url, synchronous=settings.sqlite_synchronous)
        if jobs == "trainer":
            self.trainer = Trainer(
                db,
                study,
                executor="thread",  # this process does nothing else
                lease_seconds=settings.trainer_lease_seconds,
                poll_seconds=settings.trainer_poll_seconds,
            )
            self._jobs.append(self.trainer)
            return
        if jobs == "database" or not (ping(db.engine)[0] and current_revision_of(db.engine)):
            return
        with db.write() as session:  # the study's row and its prior (version 0), once
            ensure_study(session, study)
        models = self.models = ActiveModels(
            db.read_sessions,
            study,
            self.engines,
            poll_seconds=settings.model_poll_seconds,
            database_url=settings.database_url,
        )
        models.refresh()  # warm before the first keypress
        models.start()
        self._jobs.append(models)
        writer = StepWriter(
            db, batch_ms=settings.write_batch_ms, batch_rows=settings.write_batch_rows
        )
        writer.start()
        self._jobs.append(writer)
        sockets = Sockets(settings.max_sockets_per_participant)
        sockets.watch(db, settings.claim_poll_seconds)
        self._jobs.append(sockets)
        self.game = Game(db, study, self.engines, settings, writer, sockets)
        self._jobs.append(self.game)
        if settings.trainer == "embedded":
            self.trainer = Trainer(
                db,
                study,
                executor="process",  # the fit never competes with keypresses for the GIL
                lease_seconds=settings.trainer_lease_seconds,
                poll_seconds=settings.trainer_poll_seconds,
            )
            self.trainer.start()
            self._jobs.append(self.trainer)

    def close(self) -> None:
        """Stop the jobs, the latest first (the writer stores what is pending as it
        stops), and dispose of the database's connections."""
        self.game = None
        while self._jobs:
            self._jobs.pop().stop()
        if self.db is not None:
            self.db.dispose()

    @classmethod
    @contextmanager
    def opened(cls, settings: Settings, study: StudyConfig, jobs: Jobs) -> Iterator[Runtime]:
        """A runtime opened for ``jobs`` and closed when the block ends (the CLI's)."""
        runtime = cls(settings, study)
        try:
            runtime.open(jobs)
            yield runtime
        finally:
            runtime.close()
