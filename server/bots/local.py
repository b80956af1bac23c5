"""Start ``assistlab serve`` on this machine for bots, tests and benchmarks.

One way to do it, shared by ``tests/bots``, ``tests/browser`` and
``benchmarks/bench_roundtrip.py``: a subprocess on a free loopback port, waited for
until ``/healthz`` answers, stopped (terminate, then kill) when the block ends.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

__all__ = ["ServerProcess", "free_port", "healthy", "local_server"]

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


class ServerProcess:
    """One ``assistlab serve`` subprocess on a fixed loopback port that can be killed and
    started again on the same port (tests/faults): :meth:`start`, :meth:`kill`,
    :meth:`stop`. The log is appended to by every start. ``args`` are more options of
    ``serve``. The environment is :func:`local_server`'s."""

    def __init__(
        self,
        study_file: Path,
        database_url: str,
        log_path: Path,
        *,
        settings: Mapping[str, str] | None = None,
        port: int | None = None,
        timeout_s: float = 60.0,
        preexec_fn: Callable[[], None] | None = None,
        args: Sequence[str] = (),
    ) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        self.timeout_s = timeout_s
        self.preexec_fn = preexec_fn
        self.env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith("ASSISTLAB_") and k != "DATABASE_URL"
        }
        self.env.update(TEST_SETTINGS)
        self.env.update(settings or {})
        self.cmd = [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--port",
            str(self.port),
            "--database-url",
            database_url,
            "--study",
            str(study_file),
            *args,
        ]
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> str:
        """Start the server and wait until ``/healthz`` answers 200; its URL. Raises
        RuntimeError with the end of the log if it does not come up."""
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                self.cmd,
                cwd=ROOT,
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=self.preexec_fn,
            )
        deadline = time.monotonic() + self.timeout_s
        while not healthy(self.url):
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve exited:\n{self.log_path.read_text()[-3000:]}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(
                    f"serve did not answer /healthz in {self.timeout_s:.0f} s:\n"
                    f"{self.log_path.read_text()[-3000:]}"
                )
            time.sleep(0.1)
        return self.url

    @property
    def pid(self) -> int:
        assert self.proc is not None, "not started"
        return self.proc.pid

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` (SIGKILL: no clean-up at all) and wait until the process is gone."""
        assert self.proc is not None, "not started"
        self.proc.send_signal(sig)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        """Terminate (then kill, after 15 s) the server if it runs."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def healthy(url: str) -> bool:
    """Whether ``url``'s ``/healthz`` answers 200 within a second (no proxy)."""
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(f"{url}/healthz", timeout=1) as r:
            return bool(r.status == 200)
    except OSError:
        return False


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
    log_path.write_bytes(b"")
    server = ServerProcess(
        study_file,
        database_url,
        log_path,
        settings=settings,
        timeout_s=timeout_s,
        preexec_fn=preexec_fn,
    )
    try:
        yield server.start()
    finally:
        server.stop()
