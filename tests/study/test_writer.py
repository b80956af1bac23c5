"""The keypress writer's delivery of a batch's signals (server/study/writer.py)."""

from __future__ import annotations

import asyncio
import threading
import time

from server.study.conn import Conn
from server.study.writer import PendingEvent, PendingStep, StepWriter, Stored, _tell


def test_a_batch_reaches_each_socket_on_its_loop_in_one_callback() -> None:
    loop = asyncio.new_event_loop()
    got: list[tuple[str, object]] = []
    callbacks = 0
    original = loop.call_soon_threadsafe

    def counting(*args: object) -> object:
        nonlocal callbacks
        callbacks += 1
        return original(*args)  # type: ignore[arg-type]

    loop.call_soon_threadsafe = counting  # type: ignore[method-assign,assignment]
    a = Conn(loop=loop, deliver=lambda signal: got.append(("a", signal)))
    b = Conn(loop=loop, deliver=lambda signal: got.append(("b", signal)))
    other = asyncio.new_event_loop()  # a socket on another loop: a callback of its own
    posted: list[object] = []
    c = Conn(loop=other, deliver=posted.append)
    nowhere = Conn()  # no loop: nothing to deliver to, and no error
    signals: list[tuple[Conn, object]] = [
        (a, Stored("e1", 3)),
        (b, Stored("e2", 7, opened=True)),
        (c, Stored("e3", 0)),
        (nowhere, Stored("e4", 1)),
    ]
    thread = threading.Thread(target=_tell, args=(signals,))  # from the writer's thread
    thread.start()
    thread.join()
    loop.run_until_complete(asyncio.sleep(0))
    other.run_until_complete(asyncio.sleep(0))
    loop.close()
    other.close()
    assert callbacks == 1
    assert got == [("a", Stored("e1", 3)), ("b", Stored("e2", 7, opened=True))]
    assert posted == [Stored("e3", 0)]


def test_a_closed_loop_does_not_stop_the_other_deliveries() -> None:
    closed = asyncio.new_event_loop()
    closed.close()
    live = asyncio.new_event_loop()
    posted: list[object] = []
    dead = Conn(loop=closed, deliver=lambda signal: None)
    alive = Conn(loop=live, deliver=posted.append)
    _tell([(dead, Stored("e1", 1)), (alive, Stored("e2", 2))])  # must not raise
    live.run_until_complete(asyncio.sleep(0))
    live.close()
    assert posted == [Stored("e2", 2)]


class _Recording(StepWriter):
    """A writer whose batches are recorded instead of stored (no database)."""

    def __init__(self, batch_ms: float, batch_rows: int = 256) -> None:
        self._init_batching(batch_ms, batch_rows)
        self.stored: list[tuple[float, list[int]]] = []

    def _store(self, batch: list[PendingStep | PendingEvent], fast: bool = True) -> None:
        self.stored.append((time.monotonic(), [p.seq for p in batch if isinstance(p, PendingStep)]))


def _key(seq: int, *, ends: bool = False) -> PendingStep:
    return PendingStep(Conn(), 0, "e", seq, {}, {"outcome": "reached"} if ends else None)


def _wait_for(writer: _Recording, n: int) -> None:
    deadline = time.monotonic() + 5.0
    while len(writer.stored) < n and time.monotonic() < deadline:
        time.sleep(0.005)


def test_keys_wait_for_the_window_a_trial_end_included() -> None:
    writer = _Recording(batch_ms=400.0)
    writer.start()
    try:
        t0 = time.monotonic()
        for seq in range(3):
            writer.submit(_key(seq))
        _wait_for(writer, 1)
        at, seqs = writer.stored[0]
        assert seqs == [0, 1, 2]  # one batch: the keys did not wake the writer one by one
        assert at - t0 >= 0.35  # ...and it slept through the window
        t1 = time.monotonic()
        writer.submit(_key(3))
        writer.submit(_key(4, ends=True))  # a trial's last key rides the window too
        _wait_for(writer, 2)
        at, seqs = writer.stored[1]
        assert seqs == [3, 4]
        assert at - t1 >= 0.35
    finally:
        writer.stop()


def test_a_full_batch_and_a_flush_are_stored_at_once() -> None:
    writer = _Recording(batch_ms=400.0, batch_rows=4)
    writer.start()
    try:
        t0 = time.monotonic()
        for seq in range(4):
            writer.submit(_key(seq))
        _wait_for(writer, 1)
        assert writer.stored[0][1] == [0, 1, 2, 3]
        assert writer.stored[0][0] - t0 < 0.3
        t1 = time.monotonic()
        writer.submit(_key(4))
        writer.flush()
        _wait_for(writer, 2)
        assert writer.stored[1][1] == [4]
        assert writer.stored[1][0] - t1 < 0.3
    finally:
        writer.stop()


def test_stop_stores_what_is_pending() -> None:
    writer = _Recording(batch_ms=10_000.0)
    writer.start()
    writer.submit(_key(0))
    writer.submit(_key(1))
    thread = writer._thread
    assert thread is not None
    writer.stop(timeout=5.0)
    assert [seqs for _, seqs in writer.stored] == [[0, 1]]
    assert not thread.is_alive()  # it ended, rather than waiting for work again


def test_step_row_is_the_whole_step_row() -> None:
    """server.study.play.step_row shapes every column of a step row but its id: the game,
    the keypress writer's column list and the synthetic filler all take it from there,
    so a new column cannot be left out of one of them."""
    from typing import cast

    import sqlalchemy as sa

    from server.engine import Assistant, LiveEpisode, UserModel, World, load_map, soft_values
    from server.study.models.base import utcnow
    from server.study.models.study import Step
    from server.study.play import episode_totals, step_row, trial_totals

    world = World(load_map("tiny"))
    model = UserModel(world, soft_values(world, beta=3.0))
    live = LiveEpisode(world, 0, Assistant(world, "direct", model=model), model)
    rec = live.step(0)
    now = utcnow()
    row = step_row(rec, episode_id="e", seq=0, condition="direct", decision_us=1.0, press=3)
    # but the display a key could not carry: an input log tells it later, by an UPDATE
    late = {"prev_shown_late_ms", "prev_rtt_late_ms"}
    columns = {c.name for c in cast(sa.Table, Step.__table__).columns} - {"id"} - late
    assert set(row) == columns - {"received_at"}  # the writer stamps its batch's time
    stamped = step_row(
        rec, episode_id="e", seq=0, condition="direct", decision_us=1.0, received_at=now
    )
    assert set(stamped) == columns
    assert (row["episode_id"], row["press"], row["q_keep"]) == ("e", 3, None)
    assert episode_totals([rec]) == trial_totals([rec.input], [rec.action], [rec.cost], [rec.time])
