"""Fault (e): SQLite's disk full for a few seconds while bots play: the database on a
small tmpfs of its own, filled with a ballast file that is then deleted.
docs/faults.md."""

from __future__ import annotations

import errno
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.bots.local import ServerProcess

from .conftest import (
    SETTINGS,
    BotsThread,
    check_database,
    check_summary,
    wait_for_steps,
    wait_until,
)

DISK = "32m"  # the database, its WAL, and room for the ballast
FULL_S = 3.0
WRITER_FAILED = "ERROR server.study.writer: a batch of"


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs of ``DISK`` mounted on a directory of the test's (root only)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK},mode=0700", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


def fill(path: Path) -> int:
    """Write ``path`` until the filesystem has no byte left; the bytes written."""
    written = 0
    with path.open("wb", buffering=0) as f:
        for chunk in (1 << 20, 1 << 12, 1):
            block = b"\0" * chunk
            while True:
                try:
                    f.write(block)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
                written += chunk
    return written


@pytest.mark.fault
def test_the_disk_full_for_a_few_seconds(
    tmp_path: Path, study_file: Path, small_disk: Path
) -> None:
    """The database (WAL mode) on a 32 MB tmpfs; after the bots stored 150 steps, a
    ballast file takes every byte left; the test waits for the writer's first failed
    batch in the log (it came within 0.05 s: each commit appends to the WAL), keeps the
    disk full 3 s more, and deletes the ballast.

    Observed: each batch with a key fails with ``sqlite3.OperationalError: database or
    disk is full`` (SQLITE_FULL) and is rolled back; reads still work, so each socket
    concerned gets ``write_failed`` and a ``state`` (no socket closed, no reconnect); the
    bots re-sent after a backoff (about 30 write_failed in all, 5 or 6 a bot, longest
    outage about 3.7 s). The first batch after the ballast is gone stores the re-sent
    keys, once each; the database passes the key-by-key check afterwards.
    """
    database_url = f"sqlite:///{small_disk / 'faults.db'}"
    log = tmp_path / "server.log"  # not on the small disk
    server = ServerProcess(study_file, database_url, log, settings=SETTINGS)
    url = server.start()
    ballast = small_disk / "ballast"
    try:
        bots = BotsThread(url)
        wait_for_steps(database_url, bots)
        t0 = time.monotonic()
        size = fill(ballast)
        bit = wait_until("a write fails", lambda: WRITER_FAILED in log.read_text(), 20)
        time.sleep(FULL_S)
        assert bots.running()
        ballast.unlink()
        full_s = time.monotonic() - t0
        print(f"ballast {size} bytes; first failed write after {bit:.2f} s; full {full_s:.1f} s")
        s = bots.result()
        text = log.read_text()
    finally:
        server.stop()
    check_summary(s)
    assert s["write_failed"] + s["reconnects"] > 0
    assert "database or disk is full" in text
    check_database(s, database_url)
