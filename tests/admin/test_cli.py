"""`assistlab admin`: tokens and accounts made on the command line work (or stop
working) against the real app; every error is one line and exit 2."""

from __future__ import annotations

import argparse
import io
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.admin.users import check_password
from server.cli import _build_parser, main
from server.db import make_engine, session_factory, upgrade
from server.study.models.admin import ApiToken, Researcher

from .conftest import bearer, make_app

DOCS = Path(__file__).resolve().parents[2] / "docs"
PASSWORD = "correct horse battery"


def _fail(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line: what was wrong and what is valid
    return lines[0]


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[str, str]:
    assert main(argv) == 0
    out = capsys.readouterr()
    return out.out, out.err


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'admin.db'}"
    upgrade(url)
    return url


def _rows(url: str, model: type) -> list[Any]:
    engine = make_engine(url)
    try:
        with session_factory(engine)() as s:
            return list(s.scalars(sa.select(model)).all())
    finally:
        engine.dispose()


def test_a_token_works_until_it_is_revoked(
    tmp_path: Path, db_url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    db = ["--database-url", db_url]
    app = make_app(tmp_path, db_url)
    out, err = _run(capsys, ["admin", "create-token", "--name", "ci", "--scope", "read", *db])
    token = out.strip()
    assert out.count("\n") == 1  # stdout holds the token alone: TOKEN=$(assistlab ...)
    assert token.startswith("al_")
    assert "store it now" in err
    assert "shown only this once" in err
    (row,) = _rows(db_url, ApiToken)
    assert (row.name, row.scope, row.revoked_at) == ("ci", "read", None)
    assert token not in (row.token_hash, row.prefix)
    assert token.startswith(row.prefix)

    out, _ = _run(capsys, ["admin", "list-tokens", *db])
    header, line = out.strip().splitlines()
    assert header.split() == ["id", "name", "scope", "prefix", "created", "last", "used", "revoked"]
    assert line.split()[:4] == [str(row.id), "ci", "read", row.prefix]
    assert line.split()[-2:] == ["-", "-"]  # never used, not revoked

    with TestClient(app) as client:
        assert client.get("/admin/api/summary", headers=bearer(token)).status_code == 200
        assert client.post("/admin/api/train", headers=bearer(token)).status_code == 403
        out, _ = _run(capsys, ["admin", "revoke-token", str(row.id), *db])
        assert f"API token {row.id} 'ci' revoked at" in out
        r = client.get("/admin/api/summary", headers=bearer(token))
        assert r.status_code == 401
        assert "revoked" in r.json()["detail"]
    out, _ = _run(capsys, ["admin", "list-tokens", *db])
    line = out.strip().splitlines()[1]
    assert "-" not in line.split()[-2:]  # used once, and revoked: two times


def test_a_write_token_may_write(
    tmp_path: Path, sqlite_url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    db = ["--database-url", sqlite_url]
    out, _ = _run(capsys, ["admin", "create-token", "--name", "ops", "--scope", "write", *db])
    with TestClient(make_app(tmp_path, sqlite_url)) as client:
        r = client.post("/admin/api/train", headers=bearer(out.strip()))
    assert r.status_code == 202
    assert r.json()["requested_by"] == "token:ops"


def test_accounts_from_stdin_sign_in_until_disabled(
    sqlite_url: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    db = ["--database-url", sqlite_url]
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    out, _ = _run(capsys, ["admin", "create-user", "alice", "--password-stdin", *db])
    assert out == "researcher 'alice' created (scope write)\n"
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    _run(capsys, ["admin", "create-user", "bob", "--scope", "read", "--password-stdin", *db])
    engine = make_engine(sqlite_url)
    try:
        with session_factory(engine).begin() as s:
            alice = check_password(s, "alice", PASSWORD)
            assert alice is not None
            assert alice.scope == "write"
            assert check_password(s, "alice", PASSWORD + "!") is None
            bob = check_password(s, "bob", PASSWORD)
            assert bob is not None
            assert bob.scope == "read"
        out, _ = _run(capsys, ["admin", "list-users", *db])
        lines = out.strip().splitlines()
        assert lines[0].split() == [
            "id",
            "username",
            "scope",
            "created",
            "last",
            "login",
            "disabled",
        ]
        assert [ln.split()[1:3] for ln in lines[1:]] == [["alice", "write"], ["bob", "read"]]
        assert lines[1].split()[-1] == "-"  # alice is not disabled
        out, _ = _run(capsys, ["admin", "disable-user", "alice", *db])
        assert out.startswith("researcher 'alice' disabled at ")
        with session_factory(engine).begin() as s:
            assert check_password(s, "alice", PASSWORD) is None
            assert check_password(s, "bob", PASSWORD) is not None
    finally:
        engine.dispose()
    out, _ = _run(capsys, ["admin", "list-users", *db])
    assert out.strip().splitlines()[1].split()[-1].endswith("Z")  # alice: disabled at


def test_create_user_prompts_twice(
    sqlite_url: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    db = ["--database-url", sqlite_url]
    answers = iter([PASSWORD, PASSWORD + "x"])
    prompts: list[str] = []

    def fake_getpass(prompt: str) -> str:  # stands in for the terminal
        prompts.append(prompt)
        return next(answers)

    monkeypatch.setattr("getpass.getpass", fake_getpass)
    monkeypatch.setattr("sys.stdin.isatty", lambda: True)  # as from a terminal
    line = _fail(capsys, ["admin", "create-user", "carol", *db])
    assert "passwords differ" in line
    assert len(prompts) == 2
    assert _rows(sqlite_url, Researcher) == []  # nothing was created
    answers = iter([PASSWORD, PASSWORD])
    _run(capsys, ["admin", "create-user", "carol", *db])
    assert [u.username for u in _rows(sqlite_url, Researcher)] == ["carol"]


def test_create_user_without_a_terminal_says_to_pipe_the_password(
    sqlite_url: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # a script, CI or a notebook: no terminal to prompt on (getpass would fail with EOF)
    monkeypatch.setattr("sys.stdin.isatty", lambda: False)
    line = _fail(capsys, ["admin", "create-user", "carol", "--database-url", sqlite_url])
    assert "no terminal to ask for the password on: pipe it in with --password-stdin" in line
    assert _rows(sqlite_url, Researcher) == []


@pytest.mark.parametrize(
    ("argv", "stdin", "needle"),
    [
        (["create-token", "--name", "x", "--scope", "admin"], "", "invalid choice: 'admin'"),
        (["create-token", "--scope", "read"], "", "--name"),
        (["create-token", "--name", " ", "--scope", "read"], "", "1 to 100 characters"),
        (["revoke-token", "abc"], "", "ID must be an integer >= 1"),
        (["revoke-token", "99"], "", "no API token with id 99: see `assistlab admin list-tokens`"),
        (["create-user", "dave", "--password-stdin"], "short\n", "at least 12 characters"),
        (["create-user", "dave", "--password-stdin"], "", "no password on the first line"),
        (["create-user", "bad name!", "--password-stdin"], PASSWORD, "a username is 1 to 64"),
        (["create-user", "ann", "--password-stdin"], PASSWORD, "username 'ann' is taken"),
        (["create-user", "eve", "--scope", "root"], "", "invalid choice: 'root'"),
        (["disable-user", "zed"], "", "no researcher 'zed': see `assistlab admin list-users`"),
        ([], "", "required: ACTION"),
        (["delete-everything"], "", "invalid choice: 'delete-everything'"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    sqlite_url: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    argv: list[str],
    stdin: str,
    needle: str,
) -> None:
    db = ["--database-url", sqlite_url]
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    _run(capsys, ["admin", "create-user", "ann", "--password-stdin", *db])
    monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
    assert needle in _fail(capsys, ["admin", *argv, *(db if argv else [])])


def test_the_database_must_exist_and_be_migrated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.db"
    line = _fail(capsys, ["admin", "list-tokens", "--database-url", f"sqlite:///{missing}"])
    assert "no database file" in line
    assert not missing.exists()  # not created by looking
    empty = tmp_path / "empty.db"
    sa.create_engine(f"sqlite:///{empty}").connect().close()
    line = _fail(capsys, ["admin", "list-users", "--database-url", f"sqlite:///{empty}"])
    assert "has no tables: run `assistlab db upgrade` first" in line
    line = _fail(capsys, ["admin", "list-users", "--database-url", "nosuchdb://x"])
    assert "unsupported database URL" in line
    closed = "postgresql://nobody@127.0.0.1:1/none"  # nothing listens on port 1
    line = _fail(capsys, ["admin", "list-users", "--database-url", closed])
    assert "cannot open the database" in line


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def test_every_admin_action_and_option_is_documented() -> None:
    # tests/test_docs.py checks the top-level parsers; the actions are one level down.
    text = (DOCS / "cli.md").read_text()
    section = text.split("## `assistlab admin`", 1)[1].split("\n## ", 1)[0]
    _, commands = _build_parser()
    actions = _actions(commands["admin"])
    assert set(actions) == {
        "create-token", "list-tokens", "revoke-token", "create-user", "list-users",
        "disable-user", "recovery-code",
    }  # fmt: skip
    for name, parser in actions.items():
        assert f"`assistlab admin {name}" in section, name
        for action in parser._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}" in section, f"admin {name} {flag}"
