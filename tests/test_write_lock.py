"""SQLite's one writer at a time within a process: the keypress writer goes first."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from server.db import Database, WriteLock


def _queued(lock: WriteLock, normal: int, urgent: int, timeout: float = 10.0) -> None:
    """Wait until ``normal`` and ``urgent`` holders wait for the lock."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with lock._mutex:
            if len(lock._turn._waiters) == normal and lock._urgent == urgent:  # type: ignore[attr-defined]
                return
        time.sleep(0.001)
    raise AssertionError("the holders did not queue")


class Holders:
    """Threads that take ``lock`` and record the order; the first holds it until
    :meth:`release`."""

    def __init__(self, lock: WriteLock, first: str, *, urgent: bool = False) -> None:
        self.lock, self.first = lock, first
        self.order: list[str] = []
        self.threads: list[threading.Thread] = []
        self._release = threading.Event()
        self.start(first, urgent=urgent)
        while not self.order:
            time.sleep(0.001)

    def _hold(self, name: str, urgent: bool) -> None:
        with self.lock.hold(urgent=urgent):
            self.order.append(name)
            if name == self.first:
                self._release.wait(10)

    def start(self, name: str, *, urgent: bool = False) -> None:
        thread = threading.Thread(target=self._hold, args=(name, urgent))
        self.threads.append(thread)
        thread.start()

    def release(self) -> list[str]:
        self._release.set()
        for t in self.threads:
            t.join(10)
        return self.order


def test_an_urgent_holder_goes_before_every_waiting_unit_of_work() -> None:
    lock = WriteLock()
    holders = Holders(lock, "first")
    for i in range(3):
        holders.start(f"unit{i}")
        _queued(lock, i + 1, 0)
    holders.start("writer", urgent=True)
    _queued(lock, 3, 1)
    order = holders.release()
    assert order[:2] == ["first", "writer"]  # ahead of the three that queued before it
    assert sorted(order[2:]) == ["unit0", "unit1", "unit2"]  # each once: none lost


def test_units_of_work_wait_while_the_writer_waits(tmp_path: Path) -> None:
    """Through Database.write: a unit that arrives while the writer waits goes after it,
    and every unit still runs (one at a time: never two in the lock)."""
    db = Database(f"sqlite:///{tmp_path / 'lock.db'}")
    lock = db._write_lock
    assert lock is not None
    inside = {"now": 0, "most": 0}
    order: list[str] = []
    gate = threading.Event()

    def unit(name: str, urgent: bool = False, wait: bool = False) -> None:
        with db.write(urgent=urgent):
            inside["now"] += 1
            inside["most"] = max(inside["most"], inside["now"])
            order.append(name)
            if wait:
                gate.wait(10)
            inside["now"] -= 1

    holder = threading.Thread(target=unit, args=("holder", False, True))
    holder.start()
    while not order:
        time.sleep(0.001)
    writer = threading.Thread(target=unit, args=("writer", True))
    writer.start()
    _queued(lock, 0, 1)
    late = threading.Thread(target=unit, args=("late",))
    late.start()
    _queued(lock, 1, 1)
    gate.set()
    for t in (holder, writer, late):
        t.join(10)
    db.dispose()
    assert order == ["holder", "writer", "late"]
    assert inside["most"] == 1


def test_after_the_writer_a_waiting_unit_goes_before_the_next_batch() -> None:
    # Under load the writer always wants the lock again: units must still get turns
    # (with the writer always first, hellos and joins waited past their clients' timeouts).
    lock = WriteLock()
    holders = Holders(lock, "batch0", urgent=True)
    holders.start("unit")
    _queued(lock, 1, 0)
    holders.start("batch1", urgent=True)
    _queued(lock, 1, 1)
    assert holders.release() == ["batch0", "unit", "batch1"]


def test_the_trainer_waits_for_the_write_lock(tmp_path: Path) -> None:
    """The trainer writes through the process's Database: on SQLite its lease, its runs
    and its sweep queue for the WriteLock like every other writer (they used to open
    sessions on the app's engine and skip it). While another holder has the lock, no
    write of the trainer runs; released, they all do."""
    import sqlalchemy as sa

    from server.db import upgrade
    from server.study.config import demo_study
    from server.study.models.training import TrainerRun
    from server.study.service import ensure_study
    from server.training.trainer import Trainer

    url = f"sqlite:///{tmp_path / 'trainer.db'}"
    upgrade(url)
    db = Database(url)
    study = demo_study()
    with db.write() as s:
        ensure_study(s, study)
    lock = db._write_lock
    assert lock is not None
    trainer = Trainer(db, study)
    done: dict[str, object] = {}

    def sweep_and_request() -> None:
        done["swept"] = trainer.sweep_stale()
        done["run"] = trainer.run_now(requested_by="test")

    holder = Holders(lock, "someone else")  # holds the WriteLock, not SQLite's lock
    worker = threading.Thread(target=sweep_and_request)
    worker.start()
    try:
        _queued(lock, 1, 0)  # the trainer's sweep is waiting for its turn
        time.sleep(0.3)
        assert worker.is_alive()
        assert done == {}
        with db.read() as s:  # nothing of the trainer's was written meanwhile
            assert s.scalar(sa.select(sa.func.count()).select_from(TrainerRun)) == 0
    finally:
        holder.release()
        worker.join(30)
    try:
        assert not worker.is_alive()
        assert done["swept"] == []
        run = done["run"]
        assert isinstance(run, TrainerRun)
        assert run.status == "skipped" or run.ended_at is not None
        with db.read() as s:
            assert s.scalar(sa.select(sa.func.count()).select_from(TrainerRun)) == 1
    finally:
        trainer.stop()
        db.dispose()
