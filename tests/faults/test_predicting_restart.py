"""Fault (b) for bots in time on the predicting page (docs/bots.md, "In time"): the
server killed (SIGKILL) and started again while the bots have keys in flight. Each bot's
trial keeps its clock and what its page knows across the reconnect; the keys the new
process's ``state`` leaves unacknowledged go again in order with their first display
facts, and every key is stored once."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from server.bots.local import ServerProcess
from server.engine.screen import PageTiming
from server.engine.timing import TimingModel

from .conftest import SETTINGS, STUDY, BotsThread, check_database, check_summary, wait_for_steps

PLANNED = STUDY + 'typed_ahead = "apply"\nplanned_steps = true\n\n[training]\nunseen = "response"\n'
PAGE = PageTiming(
    fast_ms=8.0, slow_ms=16.0, rotate_ms=8.0, switch_ms=12.0, predict=True, catch_up=True
)
QUICK = TimingModel(key_ms=15.0, decide_ms=20.0, reaction_ms=30.0, rtt_ms=40.0, page=PAGE)


@pytest.mark.fault
def test_predicting_bots_ride_out_a_restart(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text(PLANNED)
    database_url = f"sqlite:///{tmp_path / 'faults.db'}"
    server = ServerProcess(study, database_url, tmp_path / "server.log", settings=SETTINGS)
    url = server.start()
    try:
        bots = BotsThread(url, options={"timing": QUICK})
        wait_for_steps(database_url, bots)
        server.kill()
        time.sleep(2.0)
        assert bots.running()
        server.start()
        s = bots.result()
    finally:
        server.stop()
    check_summary(s)
    assert s["reconnects"] > 0, s["close_codes"]
    assert s["predicted"] > 0
    assert s["keydowns"] >= s["keys_sent"]
    check_database(s, database_url)
