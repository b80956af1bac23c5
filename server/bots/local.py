"""Start ``assistlab serve`` on this machine for bots, tests and benchmarks.

One way to do it, shared by ``tests/bots``, ``tests/browser`` and
``benchmarks/bench_roundtrip.py``: a subprocess on a free loopback port, waited for
until ``/healthz`` answers, stopped (terminate, then kill) when the block ends.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

__all__ = ["free_port", "local_server"]

ROOT = Path(__file__).resolve().parents[2]
# Settings every local server gets (``settings`` may override them). The per-address
# limit on ``POST /api/join`` would refuse the bots, which all join from 127.0.0.1; an
# ``ASSISTLAB_*`` variable that no setting reads is ignored, so this is harmless where
# the limit does not exist yet.
TEST_SETTINGS = {"ASSISTLAB_JOIN_RATE_LIMIT": "off"}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def local_server(
    study_file: Path,
    database_url: str,
    log_path: Path,
    *,
    settings: Mapping[str, str] | None = None,
    timeout_s: float = 60.0,
    preexec_fn: Callable[[], None] | None = None,
) -> Iterator[str]:
    """``assistlab serve`` on a free loopback port; yields its URL (``http://127.0.0.1:P``).

    The child gets this environment without any ``ASSISTLAB_*`` or ``DATABASE_URL``
    variable, plus :data:`TEST_SETTINGS` and ``settings`` (e.g.
    ``{"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0"}``).
    Raises RuntimeError with the end of the server's log if it does not come up.
    """
    port = free_port()
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("ASSISTLAB_") and k != "DATABASE_URL"
    }
    env.update(TEST_SETTINGS)
    env.update(settings or {})
    cmd = [
        sys.executable,
        "-m",
        "server.cli",
        "serve",
        "--port",
        str(port),
        "--database-url",
        database_url,
        "--study",
        str(study_file),
    ]
    url = f"http://127.0.0.1:{port}"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, preexec_fn=preexec_fn
        )
        try:
            deadline = time.monotonic() + timeout_s
            while True:
                if proc.poll() is not None:
                    raise RuntimeError(f"serve exited:\n{log_path.read_text()[-3000:]}")
                try:
                    with urllib.request.urlopen(f"{url}/healthz", timeout=1) as r:
                        if r.status == 200:
                            break
                except OSError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"serve did not answer /healthz in {timeout_s:.0f} s:\n"
                        f"{log_path.read_text()[-3000:]}"
                    )
                time.sleep(0.1)
            yield url
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
