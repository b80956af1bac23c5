"""What the commands share: the parser that fails in one line, progress on stderr, the
argparse types with their errors, the ``--database-url`` and ``--study`` options, and the
checks that a command's database exists, is migrated and holds its study.

Every command module (``server/commands/*.py`` and the ``cli`` modules beside what they
drive, listed in server/cli.py) takes these from here.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

if TYPE_CHECKING:
    from server.config import Settings
    from server.study.config import StudyConfig

__all__ = [
    "Parser",
    "ProgressBar",
    "check_output",
    "database_url_option",
    "existing_sqlite_file",
    "integer",
    "migrate",
    "missing_sqlite_file",
    "open_study_database",
    "positive",
    "positive_float",
    "require_migrated",
    "settings_from",
    "study_database",
    "study_option",
]


class Parser(argparse.ArgumentParser):
    """Errors end with one line that says what was wrong and what is valid (exit 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


class ProgressBar:
    """A text bar on stderr: redrawn in place on a terminal, a line per step otherwise."""

    def __init__(self, stream: Any = None, width: int = 30) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.start = time.monotonic()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, done: int, total: int, label: str) -> None:
        filled = int(self.width * done / max(total, 1))
        bar = "#" * filled + "." * (self.width - filled)
        text = f"[{bar}] {done}/{total} {label:<20} {time.monotonic() - self.start:6.1f}s"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= total else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def integer(name: str, low: int) -> Any:
    """An argparse type: an integer >= ``low``, with an error that says so."""

    def conv(v: str) -> int:
        try:
            n = int(v)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} must be an integer >= {low}, got {v!r}"
            ) from None
        if n < low:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= {low}, got {v}")
        return n

    return conv


def positive(name: str) -> Any:
    return integer(name, 1)


def milliseconds(name: str) -> Any:
    """An argparse type: a finite number of milliseconds >= 0, with an error that says so."""

    def conv(v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            x = float("nan")
        if not 0 <= x < float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be a number of ms >= 0, got {v!r}")
        return x

    return conv


def add_timing_options(p: argparse.ArgumentParser) -> None:
    """The simulated users' timing model (docs/users.md, "Timing"): any of these options
    puts the users in time; with none of them they are the idealised users."""
    g = p.add_argument_group(
        "users in time (docs/users.md, 'Timing'; any of these turns the timing model on)"
    )
    g.add_argument(
        "--rtt-ms",
        type=milliseconds("--rtt-ms"),
        metavar="MS",
        help="the link's round trip in ms (MTurk workers: 50 to 300)",
    )
    g.add_argument(
        "--key-ms",
        type=milliseconds("--key-ms"),
        metavar="MS",
        help="median interval between keys along a straight run (default 200)",
    )
    g.add_argument(
        "--decide-ms",
        type=milliseconds("--decide-ms"),
        metavar="MS",
        help="extra pause where the user decides: a turn, a rotation, a switch just seen "
        "(default 750)",
    )
    g.add_argument(
        "--reaction-ms",
        type=milliseconds("--reaction-ms"),
        metavar="MS",
        help="time to take in a change on the screen (default 250)",
    )
    g.add_argument(
        "--switch-after-move",
        action="store_true",
        help="the page of before issue 25: an automatic switch's turn begins after the "
        "step's own move, not with it (in view a move later)",
    )
    g.add_argument(
        "--predict",
        action="store_true",
        help="the page draws a key's step at once from the plan the server sent ahead, "
        "and sends keys as they are pressed (the game page with planned_steps; "
        "docs/users.md, 'Timing')",
    )
    g.add_argument(
        "--catch-up",
        action="store_true",
        help="the page draws faster while keys wait to be drawn",
    )
    g.add_argument(
        "--speed",
        type=positive_float("--speed"),
        metavar="X",
        help="a typist X times as fast: the intervals between keys (along a run and where "
        "it decides) divided by X; the reaction time stays",
    )


def timing_from(args: argparse.Namespace, parser: argparse.ArgumentParser) -> Any:
    """The :class:`~server.engine.timing.TimingModel` the options ask for, or None when
    none of them was given (the idealised users)."""
    from server.engine.screen import PageTiming
    from server.engine.timing import TimingModel

    given = {
        k: getattr(args, k)
        for k in ("rtt_ms", "key_ms", "decide_ms", "reaction_ms")
        if getattr(args, k, None) is not None
    }
    speed = getattr(args, "speed", None)
    after_move = bool(getattr(args, "switch_after_move", False))
    predict = bool(getattr(args, "predict", False))
    catch_up = bool(getattr(args, "catch_up", False))
    if not given and speed is None and not (after_move or predict or catch_up):
        return None
    try:
        page = PageTiming(switch_with_move=not after_move, predict=predict, catch_up=catch_up)
        model = TimingModel(**given, page=page)
        return model if speed is None else model.scaled(1.0 / speed)
    except ValueError as exc:
        parser.error(str(exc))


def positive_float(name: str) -> Any:
    """An argparse type: a finite number > 0, with an error that says so."""

    def conv(v: str) -> float:
        try:
            x = float(v)
        except ValueError:
            x = float("nan")
        if not 0 < x < float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be a number > 0, got {v!r}")
        return x

    return conv


def database_url_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--database-url",
        metavar="URL",
        help="SQLAlchemy URL (default: DATABASE_URL, else sqlite:///./assistlab.db)",
    )


def study_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--study",
        type=Path,
        metavar="FILE",
        help="a study file (TOML, docs/study-config.md); default: the demo study",
    )


def settings_from(args: argparse.Namespace, parser: argparse.ArgumentParser, **extra: Any) -> Any:
    """Settings from the environment, overridden by the options given."""
    from pydantic import ValidationError

    from server.config import Settings

    overrides = {k: v for k, v in extra.items() if v is not None}
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "settings"
        parser.error(f"bad setting {where}: {first['msg']}")


def migrate(url: str, parser: Parser) -> None:
    from sqlalchemy.exc import SQLAlchemyError

    from server.db import upgrade
    from server.observability import hide_password, scrub

    try:
        upgrade(url)
    except (SQLAlchemyError, OSError, ValueError, ImportError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        parser.error(
            f"cannot migrate the database at {hide_password(url)}: {type(exc).__name__}: "
            f"{scrub(first)}"
        )


def missing_sqlite_file(url: str) -> str | None:
    """The path of the SQLite file ``url`` names if it does not exist (opening it would
    create an empty one), else None."""
    from server.db import normalize_url

    parsed = normalize_url(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        if not Path(parsed.database).is_file():
            return str(parsed.database)
    return None


def existing_sqlite_file(url: str, parser: argparse.ArgumentParser) -> None:
    """Exit 2 with one line if ``url`` names an SQLite file that does not exist."""
    missing = missing_sqlite_file(url)
    if missing is not None:
        parser.error(f"no database file {missing!r}: check --database-url")


def require_migrated(url: str, parser: argparse.ArgumentParser) -> None:
    """Exit 2 with one line unless ``url`` is an existing database migrated to head.

    For commands that read or change a study's database but must not create one (an
    SQLite URL to a missing file would otherwise make an empty file)."""
    from server.db import current_revision, head_revision
    from server.observability import hide_password, scrub

    existing_sqlite_file(url, parser)
    shown = hide_password(url)
    try:
        revision = current_revision(url)
    except Exception as exc:  # a bad URL or a server that does not answer
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        parser.error(f"cannot open the database {shown}: {type(exc).__name__}: {scrub(first)}")
    if revision is None:
        parser.error(f"the database {shown} has no tables: run `assistlab db upgrade` first")
    if revision != head_revision():
        parser.error(
            f"the database {shown} is at revision {revision}, this version needs "
            f"{head_revision()}: run `assistlab db upgrade` first"
        )


def open_study_database(url: str, study: Any, parser: Parser) -> None:
    """Exit with one line unless ``url`` is an existing database migrated to head that
    holds ``study`` (a command must not create an empty SQLite file by opening it)."""
    from server.db import make_engine, session_factory
    from server.observability import hide_password
    from server.study.repository import Repository

    require_migrated(url, parser)
    engine = make_engine(url, readonly=True)
    try:
        with session_factory(engine)() as session:
            missing = Repository(session).get_study(study.id) is None
    finally:
        engine.dispose()
    if missing:
        parser.error(
            f"study {study.id!r} is not in {hide_password(url)}: start `assistlab serve` "
            "with it once"
        )


def study_database(args: argparse.Namespace, parser: Parser) -> tuple[Settings, StudyConfig]:
    """``(settings, study)`` of a command that reads a study's existing database
    (``--database-url``, ``--study``): exit 2 with one line unless the study file is
    valid, the database exists, is migrated to head and holds the study."""
    from server.app import load_configured_study
    from server.study.config import StudyConfigError

    settings = settings_from(args, parser, database_url=args.database_url, study_file=args.study)
    try:
        study = load_configured_study(settings)
    except StudyConfigError as exc:
        parser.error(str(exc))
    open_study_database(settings.database_url, study, parser)
    return settings, study


def check_output(path: Path | None, what: str, parser: Parser) -> None:
    """Refuse an output path we could not write, before a long run, not after it."""
    if path is None:
        return
    if path.is_dir():
        parser.error(f"{what}: {str(path)!r} is a directory; give a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        parser.error(f"{what}: directory {str(parent)!r} does not exist")
    existed = path.exists()
    try:  # the only test that does not lie (root, /proc, read-only mounts): open it
        with path.open("ab"):
            pass
        if not existed:
            path.unlink()
    except OSError as exc:
        parser.error(f"{what}: cannot write {str(path)!r}: {exc.strerror or exc}")
