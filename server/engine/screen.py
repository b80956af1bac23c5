"""What the worker had on the screen when it pressed a key, and what assistance does
with it (docs/users.md, "Timing"; the study option ``typed_ahead``).

The page (static/game) sends one key at a time and draws each step before it sends the
next; keys pressed meanwhile wait in its queue. So a key that follows an automatic switch
was often chosen before the switch was in view: it is the worker's plan for the robot it
last saw, not an answer to the switch. The key frame says when each key was pressed, when
the step before it finished drawing, and how many keys wait behind it (:class:`KeyTiming`);
:class:`UnseenRate` turns a participant's keys into the chance that its next key is
already chosen, and the live episode can hold or price a switch by it.

Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .maps import SLOW
from .world import MOVED, ROTATED, SWITCH, World

__all__ = [
    "PAGE",
    "TYPED_AHEAD",
    "KeyTiming",
    "PageClock",
    "PageTiming",
    "UnseenRate",
    "observe_key",
]

#: How assistance treats a worker who types ahead (the study option ``typed_ahead``):
#: ``apply`` every key as it comes (the paper's idealised reading); ``hold`` no automatic
#: switch after a key with keys waiting behind it on the page; ``price`` as ``hold``, and
#: every other switch priced by the chance that the next key is already chosen.
TYPED_AHEAD = ("apply", "hold", "price")


@dataclass(frozen=True)
class PageTiming:
    """How long the page draws a step, and how many keys it keeps waiting (ms).

    The one place these figures live on the Python side; ``static/game/animation.js``
    (``FAST_MS``, ``SLOW_MS``, ``ROTATE_MS``, ``SWITCH_MS``) and ``static/game/keys.js``
    (``MAX_QUEUED_KEYS``) hold the page's copies, and tests/test_js_limits.py fails when
    they differ. A blocked key or one along the wrong axis shakes the robot but does not
    hold the queue (the page's drawing ends at once)."""

    fast_ms: float = 140.0
    slow_ms: float = 420.0
    rotate_ms: float = 160.0
    switch_ms: float = 550.0
    queue: int = 3
    switch_with_move: bool = True
    """An automatic switch's turn begins with the step's own move (the robot turns as it
    moves into the cell), so that it is in view a move sooner; after the user's own
    rotation it still follows the rotation (which it undoes). ``SWITCH_WITH_MOVE`` in
    animation.js; False is the page before issue 25 (the turn after the move)."""
    predict: bool = False
    """The page draws a key's step the moment the key is pressed, from the plan the
    server sent with the step before (:attr:`LiveEpisode.plan`; docs/users.md,
    "Timing"), and sends every key as it is pressed, up to ``in_flight`` of them
    unanswered; a key the plan has no entry for (it does nothing) is drawn when its step
    arrives. False: the page of issue 25, which sends a key once the step before is
    drawn and draws a step when it arrives. static/game does this in a study with
    ``planned_steps`` (docs/game.md, "Planned steps")."""
    in_flight: int = 4
    catch_up: bool = False
    """While keys wait to be drawn, the page draws each step faster: in its time divided
    by one plus the number of keys waiting behind it (at most ``queue``), so that the
    robot keeps up with a fast typist. A slow cell stays three times a fast one. An
    automatic switch's turn is drawn in full, and the next step's move begins under it;
    a rotation or another switch waits for it (:class:`PageClock`). static/game does
    this with ``planned_steps`` (docs/game.md, "Planned steps")."""

    def __post_init__(self) -> None:
        if isinstance(self.in_flight, bool) or not (
            isinstance(self.in_flight, int) and self.in_flight >= 1
        ):
            raise ValueError(f"in_flight must be an integer >= 1, got {self.in_flight!r}")

    def own_ms(self, world: World, state_input: int, effect: int) -> float:
        """How long the page draws the user's own move or rotation of a step."""
        if effect == MOVED:
            return self.slow_ms if world.cell_type[state_input] == SLOW else self.fast_ms
        return self.rotate_ms if effect == ROTATED else 0.0

    def switch_starts_ms(self, world: World, state_input: int, effect: int) -> float:
        """When, after the step arrives, an automatic switch's turn begins."""
        if self.switch_with_move and effect != ROTATED:
            return 0.0
        return self.own_ms(world, state_input, effect)

    def draw_ms(self, world: World, state_input: int, effect: int, action: int) -> float:
        """How long the page draws a step: the move or rotation, and a switch's turn."""
        own = self.own_ms(world, state_input, effect)
        if action != SWITCH:
            return own
        return max(own, self.switch_starts_ms(world, state_input, effect) + self.switch_ms)

    def drawing(
        self, world: World, state_input: int, effect: int, action: int, waiting: int
    ) -> tuple[float, float]:
        """(how long the step holds the page before it can draw the next, when its
        drawing ends), from when it begins, with ``waiting`` keys pressed behind it.

        Without ``catch_up`` both are :meth:`draw_ms`. With it, the user's own move or
        rotation is drawn in its time divided by one plus the number of keys waiting
        (at most ``queue``), and an automatic switch's turn, still drawn in full
        (``switch_ms``: it is there to be seen), no longer holds the page: the next
        step's move begins under it."""
        full = self.draw_ms(world, state_input, effect, action)
        if not self.catch_up:
            return full, full
        pace = 1.0 / (1 + min(max(waiting, 0), self.queue))
        own = self.own_ms(world, state_input, effect) * pace
        if action != SWITCH:
            return own, own
        turn = self.switch_starts_ms(world, state_input, effect) * pace
        return max(own, turn), turn + self.switch_ms


PAGE = PageTiming()


class PageClock:
    """When the page draws each step of one trial (ms on the page's clock), for the
    simulator and the bots in time; static/game/controller.js draws the same way.

    A step's drawing begins once it is on the page (:meth:`begins`) and the step before
    no longer holds the page; a step that turns the robot (its own rotation, an automatic
    switch) also waits for an automatic switch's turn still being drawn (with
    ``catch_up`` a move goes on under it), so only one turn is ever on screen. A step's
    result has finished drawing (:meth:`draws`) when its drawing has ended and every
    step before it has finished drawing: a move drawn under a switch's turn is on screen
    with the mode the switch set only once that turn ends."""

    def __init__(self, page: PageTiming, start: float) -> None:
        self.page = page
        self.free = start  # when the next step's drawing may begin
        self.turn_end = -math.inf  # when the last automatic switch's turn ends
        self.last = start  # when the last step's result finished drawing

    def begins(self, effect: int, action: int, at: float) -> float:
        """When a step on the page from ``at`` begins to be drawn."""
        start = max(at, self.free)
        if effect == ROTATED or action == SWITCH:
            start = max(start, self.turn_end)
        return start

    def draws(
        self, world: World, state_input: int, effect: int, action: int, waiting: int, start: float
    ) -> float:
        """Draw the step from ``start`` (:meth:`begins`) with ``waiting`` keys pressed
        behind it; when its result has finished drawing."""
        busy, drawn = self.page.drawing(world, state_input, effect, action, waiting)
        self.free = start + busy
        end = max(start + drawn, self.last, self.turn_end)
        if action == SWITCH:
            self.turn_end = start + drawn
        self.last = end
        return end


@dataclass(frozen=True, slots=True)
class KeyTiming:
    """What the page says about a key (the key frame, docs/protocol.md), on its clock in
    ms: when it was pressed, when the step before it (or the trial's start) finished
    drawing, and how many keys wait behind it. ``None`` where the page did not say."""

    press_ms: float | None = None
    shown_prev_ms: float | None = None
    queued: int | None = None
    rtt_prev_ms: float | None = None

    def unseen(self, reaction_ms: float, prev_switched: bool, page: PageTiming = PAGE) -> bool:
        """Pressed before the step before had been in view for ``reaction_ms``: an
        automatic switch is in view from the start of its turn (``page.switch_ms`` before
        its drawing ends), any other step once drawn. False when the page did not say."""
        if self.press_ms is None or self.shown_prev_ms is None:
            return False
        view = self.shown_prev_ms - (page.switch_ms if prev_switched else 0.0)
        return self.press_ms < view + reaction_ms


class UnseenRate:
    """The chance that a participant's next key is chosen before an automatic switch
    made now comes into view.

    It keeps the participant's recent *decision* intervals (the time from a key to the
    next one where the next is not the same key again: where it decides, and where a
    switch would matter), ``window`` of them, across its trials. A switch made after a
    key comes into view once the key has been sent (when the page had drawn the step
    before it), has come back over the link, and its own move has been drawn; the user
    takes it in ``reaction_ms`` later. The chance is the share of the participant's
    decision intervals shorter than that (:meth:`p_before`), with a Beta(``prior_unseen``,
    ``prior_seen``) prior; :attr:`p` is the plain share of recent decision keys that
    were pressed before the step before them was in view."""

    def __init__(
        self, *, window: int = 30, prior_unseen: float = 1.0, prior_seen: float = 1.0
    ) -> None:
        if isinstance(window, bool) or not (isinstance(window, int) and window >= 1):
            raise ValueError(f"window must be an integer >= 1, got {window!r}")
        for name, v in (("prior_unseen", prior_unseen), ("prior_seen", prior_seen)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        self.window = window
        self.prior = (float(prior_unseen), float(prior_seen))
        self._recent: list[bool] = []
        self._intervals: list[float] = []

    def observe(self, unseen: bool, interval_ms: float | None = None) -> None:
        """A decision key: whether it was pressed before the step before it was in view,
        and the time since the key before it (None if unknown)."""
        self._recent.append(bool(unseen))
        del self._recent[: -self.window]
        if interval_ms is not None and math.isfinite(interval_ms) and interval_ms >= 0:
            self._intervals.append(float(interval_ms))
            del self._intervals[: -self.window]

    @property
    def p(self) -> float:
        a, b = self.prior
        return (a + sum(self._recent)) / (a + b + len(self._recent))

    def p_before(self, ms: float) -> float:
        """The chance that the participant's next decision key comes within ``ms`` of
        its last key."""
        a, b = self.prior
        k = sum(1 for x in self._intervals if x < ms)
        return (a + k) / (a + b + len(self._intervals))


def observe_key(
    rate: UnseenRate,
    key: int,
    timing: KeyTiming,
    before: tuple[int, bool, float | None] | None,
    reaction_ms: float,
    page: PageTiming = PAGE,
) -> bool:
    """Tell ``rate`` what :meth:`LiveEpisode.step <server.engine.live.LiveEpisode.step>`
    tells it of a key the page said ``timing`` of, and return whether it counted.

    ``before``: the episode's key before it (its input, whether that step switched
    automatically, its press time), None for the episode's first key. A decision key is
    one different from the key before (every first key is one): it counts as unseen
    by :meth:`KeyTiming.unseen` (``reaction_ms``, the step before's switch), with the
    time since the key before's press (None if either press is unknown). So an episode
    played or replayed anywhere, and a participant's earlier trials read back from their
    stored keys (server/study/play.py), feed a rate the same numbers."""
    last, switched, last_press = before if before is not None else (-1, False, None)
    if key == last:
        return False
    gap = None
    if timing.press_ms is not None and last_press is not None:
        gap = timing.press_ms - last_press
    rate.observe(timing.unseen(reaction_ms, switched, page), gap)
    return True
