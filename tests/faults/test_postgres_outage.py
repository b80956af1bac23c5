"""Faults (c) and (d) on PostgreSQL: the app's connections terminated and its logins
refused for a few seconds; ``INSERT`` on the game's tables revoked for a few seconds.
docs/faults.md."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from server.bots.local import ServerProcess

from .conftest import (
    SETTINGS,
    BotsThread,
    PostgresRole,
    check_database,
    check_summary,
    wait_for_steps,
)

FAULT_S = 3.0
# What a keypress writes: its step, the episode it ends or starts, its keydown log, the
# socket's events (docs/data.md)
GAME_TABLES = ("step", "episode", "keydown", "event")


@pytest.mark.fault
@pytest.mark.postgres
def test_connections_terminated_and_logins_refused(
    tmp_path: Path, study_file: Path, postgres_role: PostgresRole
) -> None:
    """``ALTER ROLE ... NOLOGIN`` for the app's own role, then ``pg_terminate_backend``
    of each of its connections, after the bots stored 150 steps; ``LOGIN`` again 3 s
    later.

    Observed: the writer's next batch fails (``AdminShutdown``, then "the connection is
    lost"), and so does the resync that would follow it, and every later hello
    (``role ... is not permitted to log in``): the server logs "game socket of participant
    ... failed" and closes the socket with 1011 (SERVER_ERROR), without a ``write_failed``
    frame first. The bots saw only 1011 closes (about 30 in all, 5 or 6 per bot at the
    backoff's pace) and reconnected until a hello was answered once LOGIN was back
    (longest outage about 3.5 s); the keys of the failed batch were not acknowledged and
    were re-sent after the new state. The claim and model listeners log "lost its
    connection; retrying" and recover by themselves.
    """
    server = ServerProcess(
        study_file, postgres_role.url, tmp_path / "server.log", settings=SETTINGS
    )
    url = server.start()
    try:
        bots = BotsThread(url)
        wait_for_steps(postgres_role.admin_url, bots)
        role = postgres_role.role
        postgres_role.sql(f'ALTER ROLE "{role}" NOLOGIN')
        for _ in range(2):  # again after 0.5 s: a login that passed just before NOLOGIN
            postgres_role.sql(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                f"WHERE usename = '{role}' AND pid <> pg_backend_pid()"
            )
            time.sleep(0.5)
        time.sleep(FAULT_S - 1.0)
        assert postgres_role.app_backends() == 0  # no login got through meanwhile
        assert bots.running()
        postgres_role.sql(f'ALTER ROLE "{role}" LOGIN')
        s = bots.result()
        log = (tmp_path / "server.log").read_text()
    finally:
        server.stop()
    check_summary(s)
    assert s["reconnects"] + s["write_failed"] + s["http_retries"] > 0
    check_database(s, postgres_role.admin_url)
    assert "not permitted to log in" in log  # the fault did bite: logins were refused


@pytest.mark.fault
@pytest.mark.postgres
def test_insert_revoked(tmp_path: Path, study_file: Path, postgres_role: PostgresRole) -> None:
    """``REVOKE INSERT ON step, episode, keydown, event FROM`` the app's role (the owner
    of the tables) after the bots stored 150 steps; ``GRANT INSERT`` again 3 s later.

    Observed: every batch with a key fails (``InsufficientPrivilege: permission denied
    for table step``); reads still work, so each socket concerned gets ``write_failed``
    and a ``state`` whose ``acked`` says what is stored, and the bot re-sends after a
    backoff (about 30 write_failed in all, 5 or 6 a bot; no socket closed, no reconnect).
    The first batch after the GRANT stores the re-sent keys; nothing is stored twice.
    """
    server = ServerProcess(
        study_file, postgres_role.url, tmp_path / "server.log", settings=SETTINGS
    )
    url = server.start()
    tables = ", ".join(GAME_TABLES)
    try:
        bots = BotsThread(url)
        wait_for_steps(postgres_role.admin_url, bots)
        role = postgres_role.role
        postgres_role.sql(f'REVOKE INSERT ON {tables} FROM "{role}"')
        time.sleep(FAULT_S)
        assert bots.running()
        postgres_role.sql(f'GRANT INSERT ON {tables} TO "{role}"')
        s = bots.result()
    finally:
        server.stop()
    check_summary(s)
    assert s["write_failed"] > 0
    check_database(s, postgres_role.admin_url)
