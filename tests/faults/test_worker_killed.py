"""Fault (a): one of two app processes killed (SIGKILL) while bots play (PostgreSQL,
``assistlab serve --workers 2``). docs/faults.md."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from server.bots.local import ServerProcess

from .conftest import (
    N_BOTS,
    SETTINGS,
    STUDY,
    BotsThread,
    PostgresRole,
    check_database,
    check_summary,
    wait_for_steps,
    wait_until,
)

# Shorter than the other faults' study (3 trials, not 5): this fault is over in a fraction
# of a second, and two app processes take long to start on a loaded machine (below).
SHORT_STUDY = STUDY.replace("trials_per_participant = 4", "trials_per_participant = 2")
STARTED = re.compile(r"Started server process \[(\d+)\]")


def _serving(log: Path) -> list[int]:
    """The app processes that logged "Started server process" and are still alive."""
    return [int(p) for p in STARTED.findall(log.read_text()) if Path(f"/proc/{p}").exists()]


def _established_on(port: int) -> set[str]:
    """Socket inodes of the TCP connections accepted on ``port`` (IPv4, ESTABLISHED)."""
    inodes = set()
    with open("/proc/net/tcp") as f:
        next(f)
        for line in f:
            parts = line.split()
            local, state, inode = parts[1], parts[3], parts[9]
            if int(local.split(":")[1], 16) == port and state == "01":
                inodes.add(inode)
    return inodes


def _sockets_of(pid: int) -> set[str]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(target[8:-1])
    return out


@pytest.mark.fault
@pytest.mark.postgres
def test_one_of_two_app_processes_killed(tmp_path: Path, postgres_role: PostgresRole) -> None:
    """``kill -9`` of the app process that holds the most game sockets, after the bots
    stored 150 steps; uvicorn's supervisor notices within about 0.5 s ("Child process
    [pid] died") and starts a new one, which takes a few seconds to import the app.

    Observed: the killed process's sockets end without a close frame (``close no close
    frame``); the bots reconnect at once and the kernel hands the new connections to the
    surviving process (the listening socket is shared), which rebuilds each episode from
    PostgreSQL. A key in flight at the kill comes back in the state's ``acked`` if its
    batch was committed, else it is re-sent. No reconnect is refused: the outage is a
    fraction of a second (longest_outage_s 0.3 to 0.4 s; 3 or 4 of 6 bots reconnected).

    Also observed, on this 2-core machine under other tests' load: importing the app
    takes longer than uvicorn's worker health check allows (``timeout_worker_healthcheck``,
    5 s), so the supervisor kills starting workers ("Child process [pid] died" before any
    "Started server process") and starts others; two workers took up to 35 s to serve.
    The test therefore waits for two "Started server process" lines, not for a count of
    deaths, and checks only that the victim's death was logged.
    """
    study_file = tmp_path / "short.toml"
    study_file.write_text(SHORT_STUDY)
    log = tmp_path / "server.log"
    settings = {**SETTINGS, "ASSISTLAB_WORKERS": "2"}
    server = ServerProcess(study_file, postgres_role.url, log, settings=settings)
    url = server.start()
    try:
        wait_until("two app processes", lambda: len(_serving(log)) >= 2)
        workers = _serving(log)
        bots = BotsThread(url)
        wait_for_steps(postgres_role.admin_url, bots)
        live = _established_on(server.port)
        victim = max(workers, key=lambda pid: len(_sockets_of(pid) & live))
        held = len(_sockets_of(victim) & live)
        assert held > 0
        os.kill(victim, 9)
        wait_until(
            "the supervisor restarts the killed process",
            lambda: f"Child process [{victim}] died" in log.read_text(),
        )
        s = bots.result()
        text = log.read_text()
    finally:
        server.stop()
    check_summary(s, episodes=N_BOTS * 3)
    assert s["reconnects"] >= 1
    assert s["close_codes"].get("close no close frame", 0) >= 1, s["close_codes"]
    check_database(s, postgres_role.admin_url)
    assert f"Child process [{victim}] died" in text
