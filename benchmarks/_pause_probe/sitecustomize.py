"""``load.py --pauses``: a probe that the load benchmark puts on the server's import path.

Python imports ``sitecustomize`` at start-up, so this runs inside the app process
without the app knowing. When ``LOAD_PAUSE_LOG`` names a file it appends two kinds of
line to it (wall-clock times, so that load.py can keep those of its window):

- ``gc <time> <generation> <ms>``: every garbage collection, from ``gc.callbacks``
  (all threads stop while one runs);
- ``start <time> <pid>`` once, when the probe is loaded;
- ``late <time> <ms>``: a thread that sleeps 5 ms at a time woke this much later than
  asked, over 10 ms: the process ran nothing else of its own meanwhile (a collection,
  another thread holding the GIL, or the core taken away).

The probe costs one short wake-up every 5 ms. Nothing of it runs without the variable.
"""

from __future__ import annotations

import gc
import os
import threading
import time

_PATH = os.environ.get("LOAD_PAUSE_LOG")
LATE_MS = 10.0
SLEEP_S = 0.005

if _PATH:
    _out = open(_PATH, "a", buffering=1)  # noqa: SIM115 (open for the process's life)
    _started: dict[int, float] = {}

    def _collection(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            _started[info["generation"]] = time.perf_counter()
            return
        began = _started.pop(info["generation"], None)
        if began is not None:
            ms = (time.perf_counter() - began) * 1000
            _out.write(f"gc {time.time():.4f} {info['generation']} {ms:.3f}\n")

    def _watch() -> None:
        while True:
            t = time.perf_counter()
            time.sleep(SLEEP_S)
            late = (time.perf_counter() - t - SLEEP_S) * 1000
            if late > LATE_MS:
                _out.write(f"late {time.time():.4f} {late:.1f}\n")

    _out.write(f"start {time.time():.4f} {os.getpid()}\n")  # the probe is in
    gc.callbacks.append(_collection)
    threading.Thread(target=_watch, name="pause-probe", daemon=True).start()
