"""README.md's commands run as written (the datasette way: a test over the docs' code).

Every command of the README's ```sh blocks (comments dropped, ``&&`` chains split) and
the command each bullet of "Other commands" opens with is either run here, as shown, in
a fresh directory with the defaults (a temporary SQLite file, ``ASSISTLAB_SECRET_KEY``
set), and must exit 0 with a sensible output, or listed in :data:`SKIPPED` with why it
cannot run on a loopback machine. A command added to the README that is neither fails
:func:`test_every_readme_command_is_run_or_skipped_with_a_reason`.

The only changes to a command as written: ``assistlab serve`` gets ``--port P`` (a free
port: several test runs share this machine) and ``http://127.0.0.1:8000`` becomes
``http://127.0.0.1:P``; a placeholder (``FILE.json``) is a file made for it. ``serve``
and ``trainer`` run until stopped: they are started, checked while they run (the
commands after them in a block run meanwhile, as "in another shell" says) and stopped
with SIGTERM, after which they must end cleanly, without a traceback.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from server.bots.local import free_port, healthy

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
BIN = Path(sys.executable).parent  # this venv's `assistlab`

SKIPPED = {
    "python3 -m venv .venv": "makes a venv: this test runs in one (.ci/run makes it)",
    ". .venv/bin/activate": "enters that venv: this test runs in one already",
    "pip install -e .": "installs from a package index: .ci/run installs the hashed locks",
    "pip install -e '.[test]'": "installs from a package index: .ci/run installs the locks",
    "pytest": "the test suite this test is part of",
    "assistlab mturk create-hit --study study.toml --url https://study.example.org/": (
        "talks to MTurk (its sandbox too needs AWS credentials and the internet); "
        "tests/requester run the verbs against a stub"
    ),
    "assistlab mturk reconcile --study study.toml": "talks to MTurk (tests/requester)",
    "assistlab mturk approve --study study.toml": "talks to MTurk (tests/requester)",
    "assistlab mturk bonus --study study.toml": "talks to MTurk (tests/requester)",
    "assistlab mturk expire --study study.toml": "talks to MTurk (tests/requester)",
    "cp deploy/env.example deploy/env": "the docker compose recipe: edits the checkout",
    "docker compose up -d --build": (
        "needs Docker and TLS certificates; tests/deploy runs the compose file's nginx"
    ),
}
# the commands the tests below run, in the README's words
SET_UP = "assistlab simulate --population stubborn --map maze --rounds 5 --episodes 40"
STUDY = (
    "cp server/study/demo.toml study.toml",
    "assistlab db upgrade",
    "assistlab admin create-user alice",
    "assistlab serve --study study.toml",
    "assistlab results --study study.toml",
    "assistlab export --study study.toml --out export/",
)
REHEARSAL = (
    "cp study.toml rehearsal.toml",
    "printf '\\n[training]\\ninclude_bots = true\\n' >> rehearsal.toml",
    "assistlab serve --study rehearsal.toml --database-url sqlite:///rehearsal.db",
    "assistlab bots --url http://127.0.0.1:8000 --n 60 --population stubborn --platform bot",
    "assistlab results --study rehearsal.toml --database-url sqlite:///rehearsal.db --include-bots",
)
REHEARSE = "assistlab rehearse --study study.toml --participants 40 --population stubborn"
OTHER = (
    "assistlab serve",
    "assistlab bots --url http://127.0.0.1:8000 --n 20",
    "assistlab db upgrade",
    "assistlab trainer",
    "assistlab models list",
    "assistlab report FILE.json...",
    "assistlab features",
)


def _sh_blocks(text: str) -> list[list[str]]:
    """The commands of each ```sh block: comments dropped, ``&&`` chains split."""
    blocks = []
    for body in re.findall(r"^```sh\n(.*?)^```", text, flags=re.S | re.M):
        commands: list[str] = []
        for line in body.splitlines():
            line = re.sub(r"(^|\s)#.*$", "", line).strip()  # no '#' inside a command here
            commands.extend(part.strip() for part in line.split("&&") if part.strip())
        blocks.append(commands)
    return blocks


def _other_commands(text: str) -> list[str]:
    """The command that opens each bullet of the section "Other commands"."""
    section = text.split("\n## Other commands\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^- `([^`]+)`", section, flags=re.M)


TEXT = README.read_text()
BLOCKS = _sh_blocks(TEXT)


def _block_with(command: str) -> list[str]:
    return next(b for b in BLOCKS if command in b)


def test_every_readme_command_is_run_or_skipped_with_a_reason() -> None:
    run = {SET_UP, REHEARSE, *STUDY, *REHEARSAL, *OTHER}
    found = [c for b in BLOCKS for c in b] + _other_commands(TEXT)
    assert found, "no commands found: has the README's layout changed?"
    unknown = sorted(set(found) - run - set(SKIPPED))
    assert not unknown, f"README commands neither run by this test nor SKIPPED: {unknown}"
    assert not run & set(SKIPPED)
    assert sorted(run | set(SKIPPED)) == sorted(set(found)), "a command left the README"
    # the blocks these tests replay, in the README's order
    assert _block_with(SET_UP)[-1] == SET_UP
    assert _block_with(STUDY[1]) == list(STUDY)
    assert _block_with(REHEARSAL[2]) == list(REHEARSAL)
    assert _block_with(REHEARSE) == [REHEARSE]
    assert _other_commands(TEXT) == list(OTHER)


class Shell:
    """A fresh directory as a new user's checkout would be (``server/`` is the
    repository's, so ``cp server/study/demo.toml`` works), an environment with none of
    this machine's ``ASSISTLAB_*`` settings but a secret key, and one free port."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd
        (cwd / "server").symlink_to(ROOT / "server")
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith("ASSISTLAB_") and k != "DATABASE_URL"
        }
        env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
        env["ASSISTLAB_SECRET_KEY"] = secrets.token_urlsafe(48)
        self.env = env

    def command(self, command: str) -> str:
        """``command`` as this shell runs it: serve on its port, the URLs pointed at it."""
        if command.startswith("assistlab serve"):
            command += f" --port {self.port}"
        return command.replace("http://127.0.0.1:8000", self.url)

    def run(
        self, command: str, *, timeout: float = 120, stdin: int | None = None
    ) -> subprocess.CompletedProcess[str]:
        """Run ``command`` to its end in bash; it must exit 0."""
        out = subprocess.run(
            ["bash", "-c", self.command(command)],
            cwd=self.cwd,
            env=self.env,
            stdin=stdin if stdin is not None else subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        assert out.returncode == 0, f"{command}: exit {out.returncode}\n{out.stdout}{out.stderr}"
        return out

    @contextmanager
    def running(self, command: str, *, ready: str | None = None) -> Iterator[Path]:
        """``command`` in the background until the block ends (its log's path): ready
        when ``/healthz`` answers (``serve``) or the log holds ``ready``; stopped with
        SIGTERM, after which it must end cleanly (exit 0, or killed by the SIGTERM it
        re-raised once shut down, as uvicorn does) with no traceback."""
        log = self.cwd / f"{command.split()[1]}-{time.monotonic_ns()}.log"
        with log.open("w") as out:
            proc = subprocess.Popen(
                ["bash", "-c", f"exec {self.command(command)}"],
                cwd=self.cwd,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                text=True,
            )
        try:
            deadline = time.monotonic() + 60
            while not (healthy(self.url) if ready is None else ready in log.read_text()):
                assert proc.poll() is None, f"{command} exited:\n{log.read_text()[-3000:]}"
                assert time.monotonic() < deadline, f"{command} not ready:\n{log.read_text()}"
                time.sleep(0.2)
            yield log
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                raise
        # uvicorn shuts down cleanly, then re-raises the signal it caught: -SIGTERM
        said = log.read_text()
        assert code in (0, -signal.SIGTERM), f"{command}: exit {code}\n{said[-3000:]}"
        assert "Traceback" not in said, said[-3000:]

    def with_terminal(self, command: str, answers: list[tuple[str, str]]) -> str:
        """Run ``command`` with a terminal as its controlling tty (it asks for a password
        there, as getpass does): each ``(prompt, line)`` of ``answers`` types ``line``
        once ``prompt`` was shown (getpass flushes what was typed before it asks). Its
        output; it must exit 0 within a minute."""
        import fcntl
        import pty
        import select
        import termios

        leader, follower = pty.openpty()

        def own_terminal() -> None:
            os.setsid()
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        proc = subprocess.Popen(
            ["bash", "-c", self.command(command)],
            cwd=self.cwd,
            env=self.env,
            stdin=follower,
            stdout=follower,
            stderr=follower,
            preexec_fn=own_terminal,
        )
        os.close(follower)
        output, unanswered, pending = "", "", list(answers)
        deadline = time.monotonic() + 60
        try:
            while time.monotonic() < deadline:
                if pending and pending[0][0] in unanswered:
                    os.write(leader, f"{pending.pop(0)[1]}\n".encode())
                    unanswered = ""  # the next prompt is looked for in what comes next
                ready, _, _ = select.select([leader], [], [], 0.5)
                if not ready:
                    continue
                try:
                    chunk = os.read(leader, 4096)
                except OSError:  # the child closed its side: it is done
                    break
                if not chunk:
                    break
                text = chunk.decode(errors="replace")
                output += text
                unanswered += text
        finally:
            os.close(leader)
            try:
                code = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                raise
        assert not pending, f"{command}: never asked {pending[0][0]!r}\n{output}"
        assert code == 0, f"{command}: exit {code}\n{output}"
        return output


@pytest.fixture
def shell(tmp_path: Path) -> Shell:
    return Shell(tmp_path)


def _json(out: subprocess.CompletedProcess[str]) -> object:
    return json.loads(out.stdout)


def test_set_up_runs_the_main_job(shell: Shell) -> None:
    """15 s here alone, 63 s while other jobs share the two cores."""
    out = shell.run(SET_UP, timeout=600)
    assert "stubborn" in out.stdout
    assert "round" in out.stdout.lower()


def test_running_a_study(shell: Shell) -> None:
    cp, upgrade, create_user, serve, results, export = STUDY
    shell.run(cp)
    shell.run(upgrade)
    assert (shell.cwd / "assistlab.db").is_file()
    password = "s3cret-passw0rd"
    said = shell.with_terminal(
        create_user, [("password for alice:", password), ("again:", password)]
    )
    assert "researcher 'alice' created" in said
    with shell.running(serve):
        table = shell.run(results).stdout
        assert "condition" in table.lower()
        shell.run(export)
    manifest = shell.cwd / "export" / "manifest.json"
    assert manifest.is_file(), sorted(p.name for p in (shell.cwd / "export").iterdir())


@pytest.mark.slow
def test_a_rehearsal_with_60_bots_against_the_defaults(shell: Shell) -> None:
    """60 bots join from one address against the default ``join_rate_limit`` (30 a
    minute): the second 30 wait their Retry-After, so this takes about 90 s."""
    shell.run(STUDY[0])
    cp, append, serve, bots, results = REHEARSAL
    shell.run(f"{cp} && {append}")
    with shell.running(serve):
        summary = _json(shell.run(bots, timeout=600))
        assert isinstance(summary, dict)
        assert (summary["ok"], summary["completed"], summary["errors"]) == (True, 60, 0)
        assert summary["failures"] == {}
        table = shell.run(results).stdout
    assert "condition" in table.lower()


@pytest.mark.slow
def test_rehearse_in_one_command(shell: Shell) -> None:
    """24 s here alone, 253 s while other jobs share the two cores."""
    shell.run(STUDY[0])
    out = shell.run(REHEARSE, timeout=1200)
    assert "40" in out.stdout
    assert "$" in out.stdout or "usd" in out.stdout.lower()


def test_other_commands_serve_and_bots(shell: Shell) -> None:
    serve, bots = OTHER[0], OTHER[1]
    with shell.running(serve):
        import urllib.request

        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(f"{shell.url}/?workerId=W1&assignmentId=A1", timeout=10) as page:
            assert page.status == 200
            assert b"<html" in page.read().lower()
        summary = _json(shell.run(bots, timeout=600))
    assert isinstance(summary, dict)
    assert (summary["ok"], summary["completed"], summary["errors"]) == (True, 20, 0)
    assert (shell.cwd / "assistlab.db").is_file()  # serve's default database


def test_other_commands_db_models_trainer(shell: Shell) -> None:
    """The trainer as a process of its own beside ``serve`` (which registers the study),
    the app's own trainer off, as the bullet says."""
    serve, upgrade, trainer, models = OTHER[0], OTHER[2], OTHER[3], OTHER[4]
    shell.run(upgrade)
    assert (shell.cwd / "assistlab.db").is_file()
    shell.env["ASSISTLAB_TRAINER"] = "off"
    with shell.running(serve), shell.running(trainer, ready="assistlab trainer: study demo"):
        versions = _json(shell.run(models))
    assert isinstance(versions, dict)
    assert versions["study"] == "demo"
    assert [v["kind"] for v in versions["versions"]] == ["prior"]  # serve's first model


def test_other_commands_report_and_features(shell: Shell) -> None:
    report, features = OTHER[5], OTHER[6]
    shell.run(
        "assistlab simulate --population stubborn --map tiny --rounds 1 --episodes 2 "
        "--json FILE.json"
    )
    table = shell.run(report.replace("FILE.json...", "FILE.json")).stdout
    assert "|" in table
    assert "stubborn" in table
    listed = shell.run(features).stdout
    assert "rotate" in listed
