"""`assistlab` with a page that draws every step in 1 ms (docs/results/predict.sh).

A bound, not a page: the page's drawing constants (server/engine/screen.py,
``PageTiming``) patched to 1 ms before the command runs, so that the round trip and the
user are all that stand between a key and its step in view.
Usage: python3 docs/results/instant_page.py simulate ... (any assistlab arguments).
"""

from __future__ import annotations

import sys

from server.engine import screen

defaults = screen.PageTiming.__init__.__defaults__
assert defaults is not None
# fast_ms, slow_ms, rotate_ms, switch_ms; the rest (queue, switch_with_move, ...) stay
screen.PageTiming.__init__.__defaults__ = (1.0, 1.0, 1.0, 1.0, *defaults[4:])

from server.cli import main  # noqa: E402  (after the patch: the options build the page)

sys.exit(main(sys.argv[1:]))
