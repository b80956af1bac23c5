"""Hot swap: every app process serves the newest accepted model versions, warmed first.

:class:`ActiveModels` holds the versions this process hands to new episodes
(``{"prior": v, "learned": v}``). A daemon thread looks for newer accepted versions every
``poll_seconds`` (on PostgreSQL a ``LISTEN`` wakes it as soon as the trainer notifies).
A new version is first *warmed*: the process builds its soft values, user-model tables
and assistants for every map and condition that will use it (what the first keypress
would otherwise pay for), and only then serves it. Running episodes keep the version
they started with (it is on their row); only episodes created afterwards get the new one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from server.db import listen
from server.observability import set_model_versions
from server.study.config import StudyConfig
from server.study.models.training import ModelVersion
from server.study.play import EngineCache
from server.training.runs import NOTIFY_CHANNEL, active_versions

__all__ = ["ActiveModels"]

logger = logging.getLogger(__name__)


class ActiveModels:
    """The model versions this process serves, kept fresh by a watcher thread."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        study: StudyConfig,
        cache: EngineCache,
        *,
        poll_seconds: float = 1.0,
        database_url: str | None = None,
    ) -> None:
        self.sessions = sessions
        self.study = study
        self.cache = cache
        self.poll_seconds = poll_seconds
        self.database_url = database_url
        self._versions: dict[str, int | None] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self.swaps: list[tuple[str, int, float]] = []  # (kind, version, warm-up seconds)
        # per kind, the version served before its last swap (its episodes still run)
        self._before: dict[str, int | None] = {}
        self.on_swap: Callable[[str, int], None] | None = None
        cache.served = self.versions  # next_episode asks the cache what this process serves

    def versions(self) -> dict[str, int | None] | None:
        """The served versions; None before the first look (then new episodes ask the
        database, as without a watcher)."""
        with self._lock:
            return None if self._versions is None else dict(self._versions)

    def refresh(self) -> dict[str, int | None]:
        """Look now; warm and serve any newer accepted version. Returns what is served."""
        with self.sessions() as session:
            found = active_versions(session, self.study.id)
            rows = {
                kind: session.get(ModelVersion, (self.study.id, v))
                for kind, v in found.items()
                if v is not None
            }
            for mv in rows.values():
                if mv is not None:
                    session.expunge(mv)
        current = self.versions() or {}
        for kind, mv in rows.items():
            if mv is None or current.get(kind) == mv.version:
                continue
            t0 = time.perf_counter()
            self._warm(kind, mv)
            seconds = time.perf_counter() - t0
            with self._lock:
                if self._versions is None:
                    self._versions = {"prior": None, "learned": None}
                self._before[kind] = self._versions[kind]
                self._versions[kind] = mv.version
            self.swaps.append((kind, mv.version, seconds))
            logger.info("serving %s model version %s (warmed in %.2f s)", kind, mv.version, seconds)
            if self.on_swap is not None:
                self.on_swap(kind, mv.version)
        with self._lock:
            if self._versions is None:
                self._versions = {"prior": None, "learned": None}
            for kind in ("prior", "learned"):
                if found[kind] is None:
                    self._versions[kind] = None
            served = dict(self._versions)
        set_model_versions(served)  # the assistlab_model_version gauge
        # Keep what is served and, per kind, what was served before its last swap
        # (episodes that started under it are still running); older versions' objects
        # are dropped, so a long study's fits do not pile up in memory.
        keep = {v for v in (*served.values(), *self._before.values()) if v is not None}
        self.cache.forget(keep)
        return served

    def _warm(self, kind: str, mv: ModelVersion) -> None:
        conditions = ["learned"] if kind == "learned" else list(self.study.conditions)
        if kind == "prior" and "learned" in self.study.conditions:
            conditions.append("learned")  # learned episodes use the prior until one exists
        for map_name in self.study.maps:
            self.cache.model(map_name, mv).warm()
            for condition in dict.fromkeys(conditions):
                if condition in self.study.conditions:
                    self.cache.assistant(map_name, condition, mv)

    # --- the watcher --------------------------------------------------------------

    def start(self) -> None:
        watcher = threading.Thread(target=self._watch, name="model-watcher", daemon=True)
        self._threads.append(watcher)
        watcher.start()
        if self.database_url is not None and self.database_url.startswith("postgres"):
            listener = threading.Thread(target=self._listen, name="model-listener", daemon=True)
            self._threads.append(listener)
            listener.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=3)

    def _watch(self) -> None:
        while not self._stop.is_set():
            try:
                self.refresh()
            except Exception:  # the database is away: serve what we have, look again
                logger.exception("model watcher could not refresh")
            self._wake.wait(self.poll_seconds)
            self._wake.clear()

    def _listen(self) -> None:
        """PostgreSQL: LISTEN for the trainer's notification and wake the watcher."""
        assert self.database_url is not None

        def wake(study_id: str) -> None:
            if study_id == self.study.id:
                self._wake.set()

        listen(self.database_url, NOTIFY_CHANNEL, wake, self._stop, what="model listener")
