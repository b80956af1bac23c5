"""``assistlab``: the command line's entry point and its list of commands.

Each command lives in a module of its own, beside what it drives where it drives one area
(``server/training/cli.py``, ``server/admin/cli.py``, ``server/requester/*_cli.py``...)
and in ``server/commands/`` otherwise; :data:`COMMAND_MODULES` lists them all, and
``assistlab --help`` prints them with a line each. What they share (options, checks) is
:mod:`server.commands.options`.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

from server.commands.options import Parser
from server.plugins import PluginError, load_plugins

__all__ = ["COMMAND_MODULES", "main"]


# Every command, and the module that holds its parser and its code. Each module has
# ``add_parser(sub) -> Parser`` (``sub`` is the subparsers action; use
# ``sub.add_parser(NAME, ...)``) and ``run(args, parser) -> int``. Imported when the
# parser is built, so keep their top level light (import heavy things inside ``run``).
COMMAND_MODULES: dict[str, str] = {
    "simulate": "server.commands.simulate",
    "features": "server.commands.features",
    "report": "server.commands.report",
    "serve": "server.commands.serve",
    "db": "server.commands.db",
    "models": "server.commands.models",
    "bots": "server.commands.bots",
    "trainer": "server.training.cli",
    "admin": "server.admin.cli",
    "export": "server.admin.export_cli",
    "results": "server.admin.results_cli",
    "mturk": "server.requester.mturk_cli",
    "rehearse": "server.requester.rehearse_cli",
    "prolific": "server.requester.prolific_cli",
}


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
    module = importlib.import_module(COMMAND_MODULES[args.command])
    return int(module.run(args, commands[args.command]))


def _build_parser() -> tuple[Parser, dict[str, Any]]:
    """The ``assistlab`` parser and each command's own (by name)."""
    p = Parser(prog="assistlab", description="Shared-autonomy studies with learned user models.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    commands = {
        name: importlib.import_module(module).add_parser(sub)
        for name, module in COMMAND_MODULES.items()
    }
    return p, commands


if __name__ == "__main__":
    raise SystemExit(main())
