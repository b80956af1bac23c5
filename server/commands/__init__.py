"""The ``assistlab`` commands that drive no one area: a module each (``add_parser`` and
``run``), and the options and checks every command shares (:mod:`server.commands.options`).
The entry point and the list of every command is server/cli.py."""
