"""docs/operations.md's backup and restore commands, run as the page writes them.

Each shell block after an ``<!-- tested: NAME -->`` comment in docs/operations.md is
run here by bash, word for word, in a scratch directory: a database filled by real
play (participants, episodes, steps, a token) is backed up, changed, restored, and must
then hold exactly the rows it held at the backup. So the page and the test cannot
drift apart.
"""

from __future__ import annotations

import os
import re
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from server.db import make_engine, normalize_url
from server.study.models.base import Base
from tests.admin.conftest import Game, join, make_app, token

ROOT = Path(__file__).resolve().parents[2]
OPERATIONS = ROOT / "docs" / "operations.md"
SECRET = "operations-test-secret-" + "x" * 30


def documented_block(name: str) -> str:
    """The ```sh block right after ``<!-- tested: name -->`` in docs/operations.md."""
    text = OPERATIONS.read_text()
    match = re.search(
        rf"<!-- tested: {re.escape(name)} -->\n```sh\n(.*?)\n```", text, flags=re.DOTALL
    )
    assert match, f"docs/operations.md has no block marked <!-- tested: {name} -->"
    return match.group(1)


def run_documented(name: str, cwd: Path, **env: str) -> None:
    """Run the block with bash (-e: the first failing command fails the test), with the
    test's own Python environment first on PATH."""
    script = documented_block(name)
    environment = {**os.environ, **env, "ASSISTLAB_SECRET_KEY": SECRET}
    environment["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{environment['PATH']}"
    for variable in ("ASSISTLAB_DATABASE_URL", "ASSISTLAB_STUDY_FILE"):
        environment.pop(variable, None)
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script],
        cwd=cwd,
        env=environment,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, (
        f"docs/operations.md block {name!r} failed ({done.returncode}):\n{script}\n"
        f"stdout: {done.stdout}\nstderr: {done.stderr}"
    )


def fill(tmp_path: Path, url: str, workers: tuple[str, ...]) -> None:
    """Real rows: the migrated schema, the study, each worker's join, consent and a
    played practice trial and first trial, and an API token."""
    app = make_app(tmp_path, url)
    with TestClient(app) as client:
        token(app, "read", f"token-{workers[0]}")
        for worker in workers:
            _, secret = join(client, worker)
            with Game(client, app, secret) as game:
                game.finish_trial()
                game.finish_trial()


def snapshot(url: str) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table (and the migration revision), in primary-key order."""
    engine = make_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            rows = {
                table.name: [
                    tuple(row)
                    for row in conn.execute(
                        sa.select(table).order_by(*table.primary_key.columns)
                    ).all()
                ]
                for table in Base.metadata.sorted_tables
            }
            rows["alembic_version"] = [
                tuple(r) for r in conn.exec_driver_sql("SELECT version_num FROM alembic_version")
            ]
    finally:
        engine.dispose()
    return rows


def assert_same_rows(before: dict[str, list[tuple[Any, ...]]], after: dict[str, Any]) -> None:
    assert before.keys() == after.keys()
    for table, rows in before.items():
        assert after[table] == rows, f"table {table} differs after the restore"


def test_sqlite_backup_and_restore_as_documented(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'assistlab.db'}"
    fill(tmp_path, url, ("W-before-1", "W-before-2"))
    before = snapshot(url)
    assert len(before["participant"]) == 2
    assert before["step"], "the fill played no keys"

    run_documented("sqlite-backup", tmp_path, DATABASE_URL=url)
    backup = tmp_path / "backups" / "assistlab.db"
    assert backup.is_file()
    assert not backup.with_name(f"{backup.name}-wal").exists()  # one self-contained file

    fill(tmp_path, url, ("W-after",))  # what happens after the backup is lost
    assert len(snapshot(url)["participant"]) == 3

    run_documented("sqlite-restore", tmp_path, DATABASE_URL=url)
    assert_same_rows(before, snapshot(url))


def test_the_sqlite_backup_is_safe_while_the_server_writes(tmp_path: Path) -> None:
    """A backup taken while another connection holds an open write transaction (what a
    running server does) succeeds, without waiting for it, and holds only committed
    rows."""
    url = f"sqlite:///{tmp_path / 'assistlab.db'}"
    fill(tmp_path, url, ("W-1",))
    before = snapshot(url)
    writer = sqlite3.connect(tmp_path / "assistlab.db", isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")  # the write lock, held across the backup
        writer.execute("DELETE FROM step")
        run_documented("sqlite-backup", tmp_path, DATABASE_URL=url)
        writer.execute("ROLLBACK")
    finally:
        writer.close()
    copy = f"sqlite:///{tmp_path / 'backups' / 'assistlab.db'}"
    assert_same_rows(before, snapshot(copy))


def test_db_restore_refuses_a_file_that_is_not_a_backup(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'assistlab.db'}"
    fill(tmp_path, url, ("W-1",))
    before = snapshot(url)
    (tmp_path / "backups").mkdir()
    (tmp_path / "backups" / "assistlab.db").write_bytes(b"not a database" * 100)
    with pytest.raises(AssertionError, match="not an assistlab SQLite database"):
        run_documented("sqlite-restore", tmp_path, DATABASE_URL=url)
    assert_same_rows(before, snapshot(url))  # the database is untouched


@pytest.mark.postgres
def test_postgres_backup_and_restore_as_documented(tmp_path: Path, postgres_url: str) -> None:
    if shutil.which("pg_dump") is None or shutil.which("pg_restore") is None:
        pytest.skip("the PostgreSQL client tools (pg_dump, pg_restore) are not installed")
    fill(tmp_path, postgres_url, ("W-before-1", "W-before-2"))
    before = snapshot(postgres_url)
    assert len(before["participant"]) == 2
    # libpq's spelling of the URL, as the page says: DATABASE_URL without +psycopg
    pg_url = normalize_url(postgres_url).set(drivername="postgresql")
    pg_env = {"PG_URL": pg_url.render_as_string(hide_password=False)}

    run_documented("postgres-backup", tmp_path, **pg_env)
    assert (tmp_path / "assistlab.dump").stat().st_size > 0

    fill(tmp_path, postgres_url, ("W-after",))
    assert len(snapshot(postgres_url)["participant"]) == 3

    run_documented("postgres-restore", tmp_path, **pg_env)
    assert_same_rows(before, snapshot(postgres_url))


def test_the_compose_commands_use_the_tested_options() -> None:
    """The docker compose variant of the PostgreSQL commands (not runnable here: no
    Docker engine) passes pg_dump and pg_restore the same options as the tested ones."""
    text = OPERATIONS.read_text()
    match = re.search(r"<!-- compose: postgres -->\n```sh\n(.*?)\n```", text, flags=re.DOTALL)
    assert match
    compose = match.group(1)
    for name, tool in (("postgres-backup", "pg_dump"), ("postgres-restore", "pg_restore")):
        tested = next(line for line in documented_block(name).splitlines() if tool in line)
        options = [word for word in tested.split() if word.startswith("--")]
        options = [o for o in options if not o.startswith(("--file", "--dbname", "--list"))]
        used = next(line for line in compose.splitlines() if f"sh -c '{tool}" in line)
        for option in options:
            assert option in used.split(), f"the compose {tool} command lacks {option}"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["db", "backup", "x.db", "--database-url", "postgresql://u:pw@h/d"], "pg_dump"),
        (["db", "restore", "x.db", "--database-url", "postgresql://u:pw@h/d"], "pg_restore"),
        (["db", "backup"], "needs a PATH"),
        (["db", "upgrade", "x.db"], "takes no PATH"),
        (["db", "backup", "exists.db"], "exists: choose a new PATH or pass --overwrite"),
        (["db", "restore", "missing.db"], "no backup file"),
    ],
)
def test_db_backup_and_restore_errors_are_one_line(
    argv: list[str],
    needle: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from server.cli import main
    from server.db import upgrade

    monkeypatch.chdir(tmp_path)
    for variable in ("DATABASE_URL", "ASSISTLAB_DATABASE_URL"):
        monkeypatch.delenv(variable, raising=False)
    upgrade("sqlite:///assistlab.db")
    (tmp_path / "exists.db").write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert needle in err[0]
    assert "pw" not in err[0]
