"""`assistlab`: the command line.

assistlab simulate [options]     the offline DAgger experiment (docs/results.md)
assistlab features               the features, families and plug-ins a model may use
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from server.engine.assist import CONDITIONS, HEURISTICS
from server.engine.features import (
    DEFAULT_MEMORY,
    FAMILIES,
    FEATURES,
    FeatureSet,
    default_features,
    expand_features,
    parse_feature_list,
)
from server.engine.maps import MapError, bundled_maps, load_map
from server.engine.users import POPULATIONS, Observation, resolve_population
from server.engine.world import INPUT_NAMES, World, WorldConfig
from server.plugins import FEATURE_GROUP, PluginError, load_plugins, plugin_of

if TYPE_CHECKING:
    from server.config import Settings
    from server.study.config import StudyConfig

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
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


def _integer(name: str, low: int) -> Any:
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


def _positive(name: str) -> Any:
    return _integer(name, 1)


def _positive_float(name: str) -> Any:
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


def _database_url_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--database-url",
        metavar="URL",
        help="SQLAlchemy URL (default: DATABASE_URL, else sqlite:///./assistlab.db)",
    )


def _study_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--study",
        type=Path,
        metavar="FILE",
        help="a study file (TOML, docs/study-config.md); default: the demo study",
    )


# Commands whose parser and code live beside what they drive. Each module has
# ``add_parser(sub) -> _Parser`` (``sub`` is the subparsers action; use
# ``sub.add_parser(NAME, ...)``) and ``run(args, parser) -> int``. Imported when the
# parser is built, so keep their top level light (import heavy things inside ``run``).
COMMAND_MODULES: dict[str, str] = {
    "trainer": "server.training.cli",
    "admin": "server.admin.cli",
    "export": "server.admin.export_cli",
    "results": "server.admin.results_cli",
    "mturk": "server.requester.mturk_cli",
    "rehearse": "server.requester.rehearse_cli",
    "prolific": "server.requester.prolific_cli",
}


def _build_parser() -> tuple[_Parser, dict[str, _Parser]]:
    p = _Parser(prog="assistlab", description="Shared-autonomy studies with learned user models.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sim = sub.add_parser(
        "simulate",
        help="run the offline DAgger experiment with simulated users",
        description="Run the DAgger experiment offline with a population of simulated "
        "users on a map and print a results table (docs/results.md).",
    )
    sim.add_argument(
        "--population",
        default="stubborn",
        help=f"simulated users: {', '.join(POPULATIONS)}, or module:Class (default: %(default)s)",
    )
    sim.add_argument(
        "--user-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a keyword argument for the user class, e.g. rho=0.5 (repeatable)",
    )
    sim.add_argument(
        "--map",
        default="maze",
        help=f"a bundled map ({', '.join(bundled_maps())}) or a path to a map "
        "file (default: %(default)s)",
    )
    sim.add_argument(
        "--rounds",
        type=_positive("--rounds"),
        default=5,
        help="DAgger rounds (default: %(default)s)",
    )
    sim.add_argument(
        "--episodes",
        type=_positive("--episodes"),
        default=40,
        help="episodes per round and condition (default: %(default)s)",
    )
    sim.add_argument(
        "--trials-per-participant",
        type=_positive("--trials-per-participant"),
        default=1,
        help="trials each simulated participant plays in a row, "
        "carrying its experience (default: %(default)s)",
    )
    sim.add_argument(
        "--practice-episodes",
        type=_integer("--practice-episodes", 0),
        default=None,
        metavar="N",
        help="direct-teleoperation episodes that fit p_me before round 0 "
        "(default: as many as --episodes)",
    )
    sim.add_argument(
        "--horizon",
        type=int,
        choices=range(0, 4),
        default=2,
        metavar="H",
        help="QMDP rollout horizon, 0..3 (default: %(default)s)",
    )
    sim.add_argument(
        "--heuristic",
        choices=HEURISTICS,
        default="takeover",
        help="cost-to-go after the rollout (default: %(default)s)",
    )
    sim.add_argument(
        "--oracle",
        action="store_true",
        help="also play the rule-aware oracle each round (a population with a "
        "fight_rate(recent) rule, such as owner): what knowing the rule is worth",
    )
    sim.add_argument(
        "--memory",
        type=int,
        choices=(1, 2, 3),
        default=DEFAULT_MEMORY,
        metavar="K",
        help="feature memory k in steps, 1..3 (default: %(default)s)",
    )
    sim.add_argument(
        "--features",
        default="default",
        metavar="NAME,...",
        help="the learned model's features: names, 'default', families with or without "
        "parameters (fight_x_u[j=2,u=rotate]), module:function, plug-ins; "
        "`assistlab features` lists them (default: %(default)s)",
    )
    sim.add_argument(
        "--conditions",
        default=",".join(CONDITIONS),
        help=f"comma-separated subset of {','.join(CONDITIONS)} (default: all)",
    )
    sim.add_argument(
        "--seed",
        type=_integer("--seed", 0),
        default=0,
        help="random seed, an integer >= 0 (default: %(default)s)",
    )
    sim.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON")
    sim.add_argument(
        "--plot", type=Path, metavar="PATH", help="write a PNG of user cost per round per condition"
    )
    sim.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    feats = sub.add_parser(
        "features",
        help="list the features and feature families a model may use (plug-ins included)",
        description="Print every registered feature (with what it is and the history "
        "fields it reads), every feature family with its parameters, and the default "
        "features: the names simulate --features and a study file's features take.",
    )
    rep = sub.add_parser(
        "report",
        help="summarise simulate --json files as Markdown tables",
        description="Read JSON files written by `assistlab simulate --json` and print "
        "Markdown: a summary of the last round per run, then each run's learning curve.",
    )
    rep.add_argument("files", nargs="+", type=Path, metavar="JSON")
    srv = sub.add_parser(
        "serve",
        help="run the study server (SQLite by default; migrations applied at start)",
        description="Run the study server. With no options it uses an embedded SQLite "
        "file and the bundled demo study; DATABASE_URL or --database-url points it at "
        "PostgreSQL. Settings come from the environment (docs/settings.md).",
    )
    srv.add_argument("--host", help="address to listen on (default: ASSISTLAB_HOST or 127.0.0.1)")
    srv.add_argument("--port", type=_integer("--port", 1), help="port (default: 8000)")
    _database_url_option(srv)
    _study_option(srv)
    srv.add_argument(
        "--workers",
        type=_integer("--workers", 1),
        help="app processes (default: 1; more need PostgreSQL)",
    )
    db = sub.add_parser(
        "db",
        help="database migrations; backup and restore of an SQLite database",
        description="Apply or inspect the database migrations (Alembic), or back up and "
        "restore an SQLite database file (PostgreSQL: pg_dump and pg_restore, "
        "docs/operations.md).",
    )
    db.add_argument(
        "action",
        choices=("upgrade", "current", "backup", "restore"),
        help="upgrade: apply every migration; current: print the revision; backup PATH: "
        "copy the SQLite database to PATH (safe while the server runs); restore PATH: "
        "replace the SQLite database with the backup at PATH (stop the server first)",
    )
    db.add_argument(
        "path", nargs="?", type=Path, metavar="PATH", help="backup and restore: the file"
    )
    db.add_argument(
        "--overwrite",
        action="store_true",
        help="backup: replace an existing PATH; restore: replace a database that has tables",
    )
    _database_url_option(db)
    models = sub.add_parser(
        "models",
        help="the study's user models: list them, refit the prior on direct data",
        description="List the study's model versions, or refit the prior p_me on the "
        "study's direct-teleoperation data (practice rounds and direct trials) and store "
        "it as the next version; new episodes use it at once (docs/cli.md).",
    )
    models.add_argument(
        "action",
        choices=("list", "fit-prior"),
        help="list: print every version; fit-prior: fit p_me and store it",
    )
    _database_url_option(models)
    _study_option(models)
    models.add_argument(
        "--min-steps",
        type=_positive("--min-steps"),
        default=200,
        help="fit-prior: store nothing with fewer direct steps than this (default: 200)",
    )
    models.add_argument(
        "--include-bots",
        action="store_true",
        help="fit-prior: count participants of platform 'bot' too (default: left out)",
    )
    bots = sub.add_parser(
        "bots",
        help="headless bot users that play the whole study over HTTP and websockets",
        description="Play the whole flow (preview, join, consent, trials, survey, submit) "
        "as N simulated workers against a running server on this machine, and print a "
        "JSON summary (docs/bots.md).",
    )
    bots.add_argument(
        "--url",
        required=True,
        help="the server, e.g. http://127.0.0.1:8000 (loopback addresses only)",
    )
    bots.add_argument("--n", type=_positive("--n"), default=20, help="bots (default: 20)")
    bots.add_argument(
        "--population",
        default="boltzmann",
        help=f"their brains: {', '.join(POPULATIONS)}, or module:Class (default: %(default)s)",
    )
    bots.add_argument(
        "--concurrency",
        type=_positive("--concurrency"),
        default=10,
        help="bots playing at once (default: 10)",
    )
    bots.add_argument(
        "--drop-every",
        type=_integer("--drop-every", 0),
        default=0,
        metavar="K",
        help="drop the connection after every K keys and reconnect (default: 0)",
    )
    bots.add_argument(
        "--platform",
        choices=("mturk", "bot"),
        default="mturk",
        help="join as MTurk workers (the sandbox submit is checked) or as platform 'bot', "
        "which `assistlab models fit-prior` leaves out (default: %(default)s)",
    )
    bots.add_argument(
        "--seed", type=_integer("--seed", 0), default=0, help="random seed (default: 0)"
    )
    bots.add_argument(
        "--outage-seconds",
        type=_positive_float("--outage-seconds"),
        default=30.0,
        metavar="S",
        help="how long each bot retries a server that cannot answer (refused or lost "
        "connections, HTTP 5xx, failed writes) before it gives up (default: 30)",
    )
    extra = {
        name: importlib.import_module(module).add_parser(sub)
        for name, module in COMMAND_MODULES.items()
    }
    return p, {
        **extra,
        "simulate": sim,
        "features": feats,
        "report": rep,
        "serve": srv,
        "db": db,
        "models": models,
        "bots": bots,
    }


def _parse_params(items: Sequence[str], parser: _Parser) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.isidentifier():
            parser.error(f"--user-param must be KEY=VALUE with KEY a name, got {item!r}")
        value: Any
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key] = value
    return out


def _check_output(path: Path | None, what: str, parser: _Parser) -> None:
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


def _dry_run(cls: type, params: dict[str, Any], world: World, parser: _Parser, name: str) -> None:
    """Build one user and let it press one key, so that a bad parameter or a broken
    plug-in fails now with one line, not as a traceback in the middle of the run."""
    try:
        user = cls(**params)
        user.begin_trial(world, 0)
        x, y, m = world.coords(world.start_state)
        u = user.act(
            Observation(world.start_state, x, y, m, False, -1, 0), np.random.default_rng(0)
        )
    except Exception as exc:  # a plug-in may raise anything: report it, do not crash
        parser.error(
            f"population {name} with {params or 'no parameters'} failed to play: "
            f"{type(exc).__name__}: {exc}"
        )
    if isinstance(u, bool) or not isinstance(u, int | np.integer) or not 0 <= u <= 4:
        parser.error(
            f"population {name}: act() must return an input 0..4 "
            f"({', '.join(INPUT_NAMES)}), got {u!r}"
        )


def _simulate(args: argparse.Namespace, parser: _Parser) -> int:
    from server.engine.simulate import SimulationConfig, run_simulation
    from server.report import format_table, plot_costs

    try:
        cls = resolve_population(args.population)
    except ValueError as exc:
        parser.error(str(exc))
    params = _parse_params(args.user_param, parser)
    try:
        grid = load_map(args.map)
    except MapError as exc:
        parser.error(str(exc))
    _dry_run(cls, params, World(grid), parser, args.population)
    conditions = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        parser.error(
            f"unknown condition(s) {', '.join(bad) or '(none)'}; valid: {', '.join(CONDITIONS)}"
        )
    try:
        names = expand_features(parse_feature_list(args.features), args.memory)
        features = FeatureSet(names=names, memory=args.memory)
    except ValueError as exc:
        parser.error(f"--features: {exc}")
    if args.oracle and not callable(getattr(cls, "fight_rate", None)):
        parser.error(
            f"--oracle: population {args.population!r} has no fight_rate(recent) rule to "
            f"give the oracle (owner has one; docs/users.md)"
        )
    _check_output(args.json, "--json", parser)
    _check_output(args.plot, "--plot", parser)
    practice = args.episodes if args.practice_episodes is None else args.practice_episodes
    cfg = SimulationConfig(
        population=args.population,
        user_params=params,
        map=args.map,
        rounds=args.rounds,
        episodes=args.episodes,
        trials_per_participant=args.trials_per_participant,
        horizon=args.horizon,
        heuristic=args.heuristic,
        oracle=args.oracle,
        seed=args.seed,
        conditions=conditions,
        practice_episodes=practice,
        features=features,
        world=WorldConfig(),
    )
    progress = None if args.no_progress else ProgressBar()
    result = run_simulation(cfg, progress)
    sys.stdout.write(format_table(result))
    try:
        if args.json is not None:
            text = json.dumps(result, indent=1, sort_keys=True, allow_nan=False)
            args.json.write_text(text + "\n")
            sys.stdout.write(f"wrote {args.json}\n")
        if args.plot is not None:
            plot_costs(result, args.plot)
            sys.stdout.write(f"wrote {args.plot}\n")
    except OSError as exc:  # checked before the run; the disk can still fill up
        parser.error(f"cannot write the results: {exc}")
    return 0


def _features(args: argparse.Namespace, parser: _Parser) -> int:
    def source(name: str) -> str:
        plugin = plugin_of(FEATURE_GROUP, name)
        return "" if plugin is None else f" (plug-in, {plugin.distribution})"

    out = ["Features: name, what it is [the history fields it reads]"]
    width = max(len(n) for n in FEATURES)
    for name, f in FEATURES.items():
        reads = "any" if f.uses is None else ", ".join(sorted(f.uses)) or "none"
        out.append(f"  {name:<{width}}  {f.doc} [{reads}]{source(name)}")
    out += ["", "Families: NAME[PARAM=VALUE,...]; a parameter left out takes every value"]
    for fam in FAMILIES.values():
        out.append(f"  {fam.name}{source(fam.name)}: {fam.doc}")
        for p in fam.params:
            vals = ", ".join(p.values)
            if p.offset is not None:
                need = p.name if p.offset == 0 else f"{p.name} + {p.offset}"
                vals += f" (A..B for a range; at most the memory: k >= {need})"
            out.append(f"      {p.name}: {vals}")
    out += ["", "default: the default features at the memory k"]
    out += [f"  k = {k}: {', '.join(default_features(k))}" for k in (1, 2, 3)]
    out += [
        "",
        "Also module:function (a function of a FeatureView, or a Feature). "
        "docs/engine.md says how to write one.",
    ]
    sys.stdout.write("\n".join(out) + "\n")
    return 0


# Commands that resolve features or populations: plug-ins are registered before they run
# (reading a study file registers them too, for the commands that only do that).
PLUGIN_COMMANDS = frozenset(
    {"simulate", "features", "serve", "trainer", "bots", "rehearse", "models"}
)


def main(argv: Sequence[str] | None = None) -> int:
    parser, commands = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command in PLUGIN_COMMANDS:
        try:
            load_plugins()
        except PluginError as exc:
            commands[args.command].error(str(exc))
    if args.command == "features":
        return _features(args, commands["features"])
    if args.command == "report":
        return _report(args, commands["report"])
    if args.command == "serve":
        return _serve(args, commands["serve"])
    if args.command == "db":
        return _db(args, commands["db"])
    if args.command == "bots":
        return _bots(args, commands["bots"])
    if args.command == "models":
        return _models(args, commands["models"])
    if args.command in COMMAND_MODULES:
        module = importlib.import_module(COMMAND_MODULES[args.command])
        return int(module.run(args, commands[args.command]))
    return _simulate(args, commands["simulate"])


def _settings(args: argparse.Namespace, parser: argparse.ArgumentParser, **extra: Any) -> Any:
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


def _migrate(url: str, parser: _Parser) -> None:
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


def _logging_config(log_format: str = "text") -> dict[str, Any]:
    """uvicorn's logging, plus the app's own loggers (``server.*``: the trainer, the
    model watcher) on the same stderr handler, at INFO; as text or JSON, paths without
    their query strings, passwords hidden (server/observability.py)."""
    from server.observability import logging_config

    return logging_config("json" if log_format == "json" else "text")


def _missing_sqlite_file(url: str) -> str | None:
    """The path of the SQLite file ``url`` names if it does not exist (opening it would
    create an empty one), else None."""
    from server.db import normalize_url

    parsed = normalize_url(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        if not Path(parsed.database).is_file():
            return str(parsed.database)
    return None


def _existing_sqlite_file(url: str, parser: argparse.ArgumentParser) -> None:
    """Exit 2 with one line if ``url`` names an SQLite file that does not exist."""
    missing = _missing_sqlite_file(url)
    if missing is not None:
        parser.error(f"no database file {missing!r}: check --database-url")


def _require_migrated(url: str, parser: argparse.ArgumentParser) -> None:
    """Exit 2 with one line unless ``url`` is an existing database migrated to head.

    For commands that read or change a study's database but must not create one (an
    SQLite URL to a missing file would otherwise make an empty file)."""
    from server.db import current_revision, head_revision
    from server.observability import hide_password, scrub

    _existing_sqlite_file(url, parser)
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


def _serve(args: argparse.Namespace, parser: _Parser) -> int:
    import uvicorn

    from server.app import create_app
    from server.config import PLACEHOLDER_SECRET
    from server.observability import hide_password, prepare_metrics_dir
    from server.study.config import StudyConfigError

    settings = _settings(
        args,
        parser,
        host=args.host,
        port=args.port,
        database_url=args.database_url,
        study_file=args.study,
        workers=args.workers,
    )
    try:  # the study first: a bad file should not leave a new database behind
        app = create_app(settings)
    except StudyConfigError as exc:
        parser.error(str(exc))
    logging_config = _logging_config(settings.log_format)
    _migrate(settings.database_url, parser)
    if settings.secret_key == PLACEHOLDER_SECRET:
        sys.stderr.write(
            f"assistlab: warning: the secret key is the placeholder {PLACEHOLDER_SECRET!r}: "
            "anyone who knows it can forge session tokens; set ASSISTLAB_SECRET_KEY (it is "
            "refused in production)\n"
        )
    sys.stderr.write(
        f"assistlab: study {app.state.study.id} on {hide_password(settings.database_url)}, "
        f"http://{settings.host}:{settings.port}/\n"
    )
    # Several processes: metrics in files of one directory, so that a scrape of any of
    # them sees all (prometheus-client's multiprocess mode; docs/monitoring.md).
    prepare_metrics_dir(settings.workers)
    # The websocket layer's own frame cap (4x the protocol's, so a frame just above
    # max_frame_bytes still gets the documented too_large error) and no per-message
    # compression: a 15 KB compressed frame must not inflate to 15 MiB in memory.
    websocket_options: dict[str, Any] = {
        "ws_max_size": 4 * settings.max_frame_bytes,
        "ws_per_message_deflate": False,
        **_limits(settings),
    }
    if settings.workers > 1:
        # Several processes import the app themselves: hand them the settings by env.
        for key, value in (
            ("DATABASE_URL", settings.database_url),
            ("STUDY_FILE", settings.study_file),
            ("HEADER_TIMEOUT_SECONDS", settings.header_timeout_seconds),
            ("MAX_HEADER_BYTES", settings.max_header_bytes),
            ("LOG_FORMAT", settings.log_format),
        ):
            if value is not None:
                os.environ[f"ASSISTLAB_{key}"] = str(value)
        uvicorn.run(
            "server.app:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            # uvicorn's supervisor restarts a worker that does not answer its health
            # check within this; its default (5 s) is shorter than a worker's start-up
            # (importing the app: about 7 s on a loaded 2-core machine), so workers were
            # killed while they started and two took up to 35 s to serve
            timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
            log_level="info",
            log_config=logging_config,
            **websocket_options,
        )
    else:
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_level="info",
            log_config=logging_config,
            **websocket_options,
        )
    return 0


WORKER_HEALTHCHECK_S = 30


def _limits(settings: Any) -> dict[str, Any]:
    """uvicorn's options for the limits in ``settings`` (docs/settings.md, "Limits"):
    the guarded HTTP protocol (a deadline and a cap for request heads), the keep-alive
    timeout and the concurrency cap; the open-file limit raised to its hard limit so
    that the cap, not the file table, is what a flood of connections meets."""
    import resource

    from server.security import GuardedHttpTools

    GuardedHttpTools.configure(settings.header_timeout_seconds, settings.max_header_bytes)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = hard if hard != resource.RLIM_INFINITY else max(soft, 65536)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    if soft != resource.RLIM_INFINITY and settings.limit_concurrency > soft - 64:
        sys.stderr.write(
            f"assistlab: warning: limit_concurrency {settings.limit_concurrency} is above "
            f"the open-file limit {soft} less a margin: raise `ulimit -n`\n"
        )
    return {
        "http": GuardedHttpTools,
        "timeout_keep_alive": settings.keep_alive_seconds,
        "limit_concurrency": settings.limit_concurrency,
        "server_header": False,  # no `server: uvicorn` to tell a scanner what runs here
    }


def _bots(args: argparse.Namespace, parser: _Parser) -> int:
    from server.bots import run_bots

    try:
        summary = run_bots(
            args.url,
            args.n,
            args.population,
            concurrency=args.concurrency,
            drop_every=args.drop_every,
            seed=args.seed,
            platform=args.platform,
            outage_s=args.outage_seconds,
        )
    except ValueError as exc:
        parser.error(str(exc).splitlines()[0])
    sys.stdout.write(json.dumps(summary) + "\n")
    return 0 if summary["ok"] else 1


def _db(args: argparse.Namespace, parser: _Parser) -> int:
    from server.db import current_revision

    settings = _settings(args, parser, database_url=args.database_url)
    if args.action in ("backup", "restore"):
        if args.path is None:
            parser.error(f"db {args.action} needs a PATH: assistlab db {args.action} PATH")
        return _db_copy(args.action, settings.database_url, args.path, args.overwrite, parser)
    if args.path is not None:
        parser.error(f"db {args.action} takes no PATH (only backup and restore do)")
    if args.action == "upgrade":
        _migrate(settings.database_url, parser)
    elif _missing_sqlite_file(settings.database_url):
        # `current` must not create the file by opening it: no file, no tables
        sys.stdout.write("(empty)\n")
        return 0
    sys.stdout.write(f"{current_revision(settings.database_url) or '(empty)'}\n")
    return 0


def _sqlite_path(url: str, action: str, parser: _Parser) -> Path:
    """The file of an SQLite ``url``; exit 2 with one line for any other database."""
    from server.db import normalize_url

    parsed = normalize_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        parser.error(
            f"db {action} copies SQLite database files; for {parsed.get_backend_name()} use "
            "pg_dump --format=custom and pg_restore (docs/operations.md)"
        )
    return Path(str(parsed.database))


def _sqlite_check(conn: Any, what: str, parser: _Parser) -> str:
    """The Alembic revision of the SQLite database ``conn``; exit 2 unless it is an
    intact assistlab database."""
    import sqlite3

    try:
        problems = [row[0] for row in conn.execute("PRAGMA integrity_check")]
        revision = conn.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.DatabaseError as exc:
        parser.error(f"{what} is not an assistlab SQLite database: {exc}")
    if problems != ["ok"]:
        parser.error(f"{what} fails SQLite's integrity check: {problems[0]}")
    if revision is None:
        parser.error(f"{what} has no migration revision: not an assistlab database")
    return str(revision[0])


def _db_copy(action: str, url: str, path: Path, overwrite: bool, parser: _Parser) -> int:
    """``db backup`` and ``db restore`` of an SQLite file, with SQLite's online backup
    API: the copy is one consistent snapshot, taken under a read transaction, so a
    backup is safe while the server writes (WAL mode lets it go on writing)."""
    import sqlite3

    database = _sqlite_path(url, action, parser)
    if action == "backup":
        source, target = database, path
        if not source.is_file():
            parser.error(f"no database file {str(source)!r}: check --database-url")
        if target.exists() and not overwrite:
            parser.error(f"{target} exists: choose a new PATH or pass --overwrite")
    else:
        source, target = path, database
        if not source.is_file():
            parser.error(f"no backup file {str(source)!r}")
    # read the source without creating or changing it; write a temporary file beside the
    # target and rename it, so that a failed copy never leaves half a database
    src = sqlite3.connect(f"{source.resolve().as_uri()}?mode=ro", uri=True)
    try:
        revision = _sqlite_check(src, str(source), parser)
        if action == "restore" and target.is_file() and not overwrite:
            old = sqlite3.connect(f"{target.resolve().as_uri()}?mode=ro", uri=True)
            try:
                tables = old.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'")
                has_tables = bool(tables.fetchone()[0])
            finally:
                old.close()
            if has_tables:
                parser.error(
                    f"{target} has tables: stop the server, then pass --overwrite to "
                    "replace them with the backup"
                )
        if action == "backup":
            partial = target.with_name(f".{target.name}.partial")
            partial.unlink(missing_ok=True)
            dst = sqlite3.connect(partial)
            try:
                src.backup(dst)
                dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
                _sqlite_check(dst, str(partial), parser)
            finally:
                dst.close()
            partial.replace(target)
        else:
            # into the live file through SQLite itself (its WAL and locks included),
            # not by replacing the file under connections that may still hold it
            dst = sqlite3.connect(target, timeout=30)
            try:
                src.backup(dst)
                dst.execute("PRAGMA journal_mode=WAL")
                _sqlite_check(dst, str(target), parser)
            finally:
                dst.close()
    finally:
        src.close()
    verb = "backed up" if action == "backup" else "restored"
    sys.stdout.write(
        f"{verb} {source} to {target} ({target.stat().st_size} bytes, revision {revision})\n"
    )
    return 0


def _open_study_database(url: str, study: Any, parser: _Parser) -> None:
    """Exit with one line unless ``url`` is an existing database migrated to head that
    holds ``study`` (a command must not create an empty SQLite file by opening it)."""
    from server.db import make_engine, session_factory
    from server.observability import hide_password
    from server.study.repository import Repository

    _require_migrated(url, parser)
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


def _study_database(args: argparse.Namespace, parser: _Parser) -> tuple[Settings, StudyConfig]:
    """``(settings, study)`` of a command that reads a study's existing database
    (``--database-url``, ``--study``): exit 2 with one line unless the study file is
    valid, the database exists, is migrated to head and holds the study."""
    from server.app import load_configured_study
    from server.study.config import StudyConfigError

    settings = _settings(args, parser, database_url=args.database_url, study_file=args.study)
    try:
        study = load_configured_study(settings)
    except StudyConfigError as exc:
        parser.error(str(exc))
    _open_study_database(settings.database_url, study, parser)
    return settings, study


def _models(args: argparse.Namespace, parser: _Parser) -> int:
    from server.runtime import Database
    from server.study.repository import Repository
    from server.study.training import fit_prior

    settings, study = _study_database(args, parser)
    db = Database(settings.database_url)
    try:  # the app's units of work: fit-prior writes one, the listing only reads
        with db.write() if args.action == "fit-prior" else db.read() as session:
            repo = Repository(session)
            out: dict[str, Any]
            if args.action == "fit-prior":
                fit = fit_prior(
                    session, study, min_steps=args.min_steps, include_bots=args.include_bots
                )
                out = {
                    "study": study.id,
                    "stored": fit.version is not None,
                    "version": fit.version.version if fit.version is not None else None,
                    "beta": fit.beta,
                    "w_time": fit.w_time,
                    "w_input": fit.w_input,
                    "n_steps": fit.n_steps,
                    "n_episodes": fit.n_episodes,
                    "nll": fit.nll,
                    "skipped_changed_map": fit.skipped_changed_map,
                }
                if fit.version is None:
                    out["reason"] = (
                        f"{fit.n_steps} direct steps, fewer than --min-steps {args.min_steps}"
                    )
            else:
                out = {
                    "study": study.id,
                    "versions": [
                        {
                            "version": mv.version,
                            "kind": mv.kind,
                            "created_at": mv.created_at.isoformat(),
                            "prior": mv.prior,
                            "status": mv.status,
                            "dagger_round": mv.dagger_round,
                            "parent_version": mv.parent_version,
                            "n_steps": mv.n_steps,
                            "n_episodes": mv.n_episodes,
                            "lambda": mv.lambda_,
                            "train_nll": mv.train_nll,
                            "heldout_nll": mv.heldout_nll,
                            "heldout_nll_active": mv.heldout_nll_active,
                            "theta_by_feature": dict(zip(mv.features, mv.theta, strict=False)),
                            "activated_at": mv.activated_at.isoformat()
                            if mv.activated_at
                            else None,
                            "reason": mv.reason,
                            "note": mv.note,
                        }
                        for mv in repo.list_model_versions(study.id)
                    ],
                }
    finally:
        db.dispose()
    sys.stdout.write(json.dumps(out, indent=2) + "\n")
    return 0


def _report(args: argparse.Namespace, parser: _Parser) -> int:
    from server.report import markdown_report, validate_result

    results = []
    for path in args.files:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            parser.error(f"cannot read {path}: {exc}")
        problem = validate_result(data)
        if problem:
            parser.error(f"{path} is not a file written by `assistlab simulate --json`: {problem}")
        results.append((path, data))
    sys.stdout.write(markdown_report(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
