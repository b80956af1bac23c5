"""Headless bot users (docs/bots.md): simulated users playing the whole study flow as
MTurk sandbox workers over real HTTP and websockets, against a server on this machine.

- :func:`run_bots` (runner.py): N bots, a bounded number at a time, one JSON summary
- :class:`Bot` (client.py): one worker; :class:`BotConfig`, :class:`BotResult`
  (config.py): what it is told and what it reports
"""

from .client import Bot
from .config import BotConfig, BotError, BotResult, check_loopback
from .runner import run_bots, run_bots_async, summarise

__all__ = [
    "Bot",
    "BotConfig",
    "BotError",
    "BotResult",
    "check_loopback",
    "run_bots",
    "run_bots_async",
    "summarise",
]
