"""Fault (b): the whole server killed (SIGKILL) and started again while bots play
(SQLite). docs/faults.md."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from server.bots.local import ServerProcess

from .conftest import SETTINGS, BotsThread, check_database, check_summary, wait_for_steps

DOWN_S = 3.0


@pytest.mark.fault
def test_the_server_killed_and_restarted_on_sqlite(tmp_path: Path, study_file: Path) -> None:
    """``kill -9`` of ``assistlab serve`` (one process, SQLite in WAL mode) after the
    bots stored their first 150 steps; the same command on the same port 3 s later.

    Observed: every open socket ends without a close frame (the bots' close_codes
    ``close no close frame``, one per bot: all 6 were playing); reconnects meanwhile fail
    with ``ConnectionRefusedError`` (52 to 73 in all) until the new process listens,
    4 to 6 s after it is started on a loaded machine (longest outage 7 to 9 s). No bot
    was in an HTTP call at the kill in these runs (http_retries 0; the HTTP side is
    test_the_server_not_up_yet_when_the_bots_arrive and test_lost_answers.py).
    The new process replays each running episode from the database: the keys committed
    before the kill come back in the hello's ``state.acked`` (acknowledged then, if their
    ``ack`` was lost with the process), the rest are re-sent and stored once.
    """
    database_url = f"sqlite:///{tmp_path / 'faults.db'}"
    server = ServerProcess(study_file, database_url, tmp_path / "server.log", settings=SETTINGS)
    url = server.start()
    try:
        bots = BotsThread(url)
        wait_for_steps(database_url, bots)
        server.kill()  # SIGKILL: no shutdown, no last write, no close frames
        time.sleep(DOWN_S)
        assert bots.running()
        server.start()
        s = bots.result()
    finally:
        server.stop()
    check_summary(s)
    assert s["reconnects"] > 0, s["close_codes"]
    assert s["longest_outage_s"] >= DOWN_S * 0.5
    assert s["close_codes"].get("close no close frame", 0) > 0, s["close_codes"]
    check_database(s, database_url)
    log = (tmp_path / "server.log").read_text()
    assert log.count("Started server process") == 2


@pytest.mark.fault
def test_the_server_not_up_yet_when_the_bots_arrive(tmp_path: Path, study_file: Path) -> None:
    """The bots start against a port nothing listens on yet; ``assistlab serve`` is
    started there 2 s later (the HTTP side of an outage: every bot is in its preview).

    Observed: each bot's ``GET /healthz`` fails with ``ConnectError`` (connection
    refused) and is retried with the backoff (9 to 13 times a bot, 56 to 76 in all: 2 s
    before the start and 4 to 5 s more while the server imports and migrates on a loaded
    machine) until the server answers; then the whole flow goes through.
    """
    database_url = f"sqlite:///{tmp_path / 'faults.db'}"
    server = ServerProcess(study_file, database_url, tmp_path / "server.log", settings=SETTINGS)
    bots = BotsThread(server.url)
    try:
        time.sleep(2.0)
        assert bots.running()
        server.start()
        s = bots.result()
    finally:
        server.stop()
    check_summary(s)
    assert s["http_retries"] >= 6  # at least one retry per bot
    assert all(b["http_retries"] >= 1 for b in s["per_bot"])
    assert all("GET /healthz: ConnectError" in b["incidents"][0] for b in s["per_bot"])
    assert s["reconnects"] == 0
    check_database(s, database_url)
