"""`assistlab serve` and `assistlab db` as a new user meets them."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx2
import pytest

from server.cli import main
from server.db import head_revision


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_db_upgrade_then_current(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    url = f"sqlite:///{tmp_path / 'a.db'}"
    assert main(["db", "current", "--database-url", url]) == 0
    assert capsys.readouterr().out.strip() == "(empty)"
    assert not (tmp_path / "a.db").exists()  # asking did not create it
    assert main(["db", "upgrade", "--database-url", url]) == 0
    assert capsys.readouterr().out.strip() == head_revision()
    assert main(["db", "upgrade", "--database-url", url]) == 0  # a no-op the second time
    assert capsys.readouterr().out.strip() == head_revision()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["serve", "--database-url", "mysql://u:pw@host/db"], "unsupported database URL"),
        (["serve", "--port", "70000"], "port"),
        (["db", "upgrade", "--database-url", "sqlite:////proc/none/x.db"], "cannot migrate"),
        (
            ["db", "upgrade", "--database-url", "postgresql://u:pw-s3cret@127.0.0.1:1/x"],
            "cannot migrate the database at postgresql://u:***@127.0.0.1:1/x",
        ),
        (
            ["models", "list", "--database-url", "postgresql://u:pw-s3cret@127.0.0.1:1/x"],
            "cannot open the database postgresql://u:***@127.0.0.1:1/x",
        ),
    ],
)
def test_bad_settings_are_one_line(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert needle in err[0]
    assert "pw" not in err[0]  # no password in an error message


def test_bad_study_file_stops_serve_before_the_database(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = tmp_path / "study.toml"
    study.write_text('id = "x"\nname = "X"\nmaps = ["open"]\nconditions = ["magic"]\n')
    db = tmp_path / "s.db"
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--study", str(study), "--database-url", f"sqlite:///{db}"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "conditions" in err
    assert "magic" in err
    assert not db.exists()


def test_serve_starts_on_sqlite_with_no_other_service(tmp_path: Path) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.endswith("DATABASE_URL")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(port)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        body = None
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and body is None:
            try:
                r = httpx2.get(f"http://127.0.0.1:{port}/healthz", timeout=1.0)
                body = r.json()
            except httpx2.HTTPError:
                time.sleep(0.2)
        assert body == {"status": "ok"}  # the details need an admin token (test_observability)
        assert (tmp_path / "assistlab.db").exists()  # the embedded default
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert "study demo" in out
