"""The game's colours, told apart under normal vision and red-green colour blindness.

The colours are read from static/game/render.js (its ``COLOURS`` table, and the
robot's outline and the switch halo that ``drawRobot`` writes as literals), never copied
here, so a change of palette is checked. Each pair that a participant must tell apart
needs a WCAG 2 contrast ratio of at least 3:1 (the non-text contrast of WCAG 2.1's
success criterion 1.4.11) under normal vision and under simulated protanopia and
deuteranopia.

The simulation: Machado, G. M., Oliveira, M. M. & Fernandes, L. A. F. (2009), "A
Physiologically-based Model for Simulation of Color Vision Deficiency", IEEE Transactions
on Visualization and Computer Graphics 15(6), 1291-1298, doi:10.1109/TVCG.2009.113; the
matrices for severity 1.0 (dichromacy) as published with the paper at
https://www.inf.ufrgs.br/~oliveira/pubs_files/CVD_Simulation/CVD_Simulation.html,
applied to linear RGB (sRGB decoded, multiplied, clipped to [0, 1]). Translucent paint
(the halo) is blended over the cell in sRGB, as a canvas does, before the simulation.

``python tests/test_palette.py`` prints every pair's ratios, the checked ones and those
only reported (the blocked robot's red, the other goals' grey ring, the halo).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

RENDER_JS = Path(__file__).resolve().parents[1] / "static" / "game" / "render.js"
BOARD_JS = Path(__file__).resolve().parents[1] / "static" / "admin" / "board.js"
MIN_CONTRAST = 3.0

RGB = tuple[float, float, float]  # sRGB, each in [0, 1]
Matrix = tuple[RGB, RGB, RGB]

# Machado, Oliveira & Fernandes (2009), severity 1.0; rows give linear R, G, B out.
VISIONS: dict[str, Matrix | None] = {
    "normal": None,
    "protanopia": (
        (0.152286, 1.052583, -0.204868),
        (0.114503, 0.786281, 0.099216),
        (-0.003882, -0.048116, 1.051998),
    ),
    "deuteranopia": (
        (0.367322, 0.860646, -0.227968),
        (0.280085, 0.672501, 0.047413),
        (-0.011820, 0.042940, 0.968881),
    ),
}


# --- colour arithmetic --------------------------------------------------------------------


def _decode(c: float) -> float:
    """sRGB to linear light (IEC 61966-2-1, the threshold WCAG 2 uses)."""
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def _encode(c: float) -> float:
    return 12.92 * c if c <= 0.0031308 else 1.055 * c ** (1 / 2.4) - 0.055


def simulate(rgb: RGB, vision: str) -> RGB:
    """``rgb`` as seen under ``vision`` (sRGB in, sRGB out)."""
    matrix = VISIONS[vision]
    if matrix is None:
        return rgb
    lin = [_decode(c) for c in rgb]
    out = [min(1.0, max(0.0, sum(m * c for m, c in zip(row, lin, strict=True)))) for row in matrix]
    return (_encode(out[0]), _encode(out[1]), _encode(out[2]))


def luminance(rgb: RGB) -> float:
    """WCAG 2's relative luminance."""
    r, g, b = (_decode(c) for c in rgb)
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def contrast(a: RGB, b: RGB, vision: str = "normal") -> float:
    """WCAG 2's contrast ratio of ``a`` and ``b`` as seen under ``vision``."""
    la, lb = sorted((luminance(simulate(a, vision)), luminance(simulate(b, vision))))
    return (lb + 0.05) / (la + 0.05)


def over(top: RGB, alpha: float, under: RGB) -> RGB:
    """``top`` painted with ``alpha`` over ``under`` (source-over, in sRGB like a canvas)."""
    return (
        alpha * top[0] + (1 - alpha) * under[0],
        alpha * top[1] + (1 - alpha) * under[1],
        alpha * top[2] + (1 - alpha) * under[2],
    )


def _hex(rgb: RGB) -> str:
    return "#" + "".join(f"{round(c * 255):02x}" for c in rgb)


# --- render.js ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Paint:
    """A colour as render.js writes it: ``rgb`` with an alpha between two bounds (a
    pulsing halo's), ``source`` what the code says."""

    rgb: RGB
    alpha: tuple[float, float]
    source: str


@dataclass(frozen=True)
class Palette:
    fast: Paint
    slow: Paint
    wall: Paint
    own_tint: Paint | None  # the participant's goal cell, filled under the grid
    own_ring: Paint
    other_ring: Paint
    ring_widths: tuple[str, str]  # the own and the other rings' lineWidth, as written
    goal_label: bool  # a "your goal" label is drawn
    label_box: Paint
    label_text: Paint
    robot: Paint
    blocked: Paint  # the robot's body during a blocked move's shake
    outline: Paint
    arrows: Paint
    halo: Paint


def _function(src: str, name: str) -> str:
    """The source of render.js's function ``name`` (up to its closing brace at column 0)."""
    match = re.search(rf"^(?:export )?function {name}\(.*?^\}}", src, re.S | re.M)
    assert match, f"render.js has no function {name}: update tests/test_palette.py"
    return match.group(0)


def _colours(src: str) -> dict[str, str]:
    match = re.search(r"export const COLOURS = Object\.freeze\(\{(.*?)\}\);", src, re.S)
    assert match, "render.js has no `export const COLOURS = Object.freeze({...})`"
    return dict(re.findall(r'(\w+):\s*"([^"]+)"', match.group(1)))


def _paint(expr: str, colours: dict[str, str], pulse: tuple[float, float] = (1.0, 1.0)) -> Paint:
    """A colour expression of render.js: ``COLOURS.name``, ``"#rrggbb"``,
    ``"rgba(r, g, b, a)"`` or the halo's template ``rgba(r, g, b, ${a + b * pulse})``."""
    expr = expr.strip()
    if m := re.fullmatch(r"COLOURS\.(\w+)", expr):
        name = m.group(1)
        assert name in colours, f"render.js uses COLOURS.{name}, which COLOURS does not have"
        inner = _paint(f'"{colours[name]}"', colours, pulse)
        return Paint(inner.rgb, inner.alpha, f"COLOURS.{name} {colours[name]}")
    text = expr.strip("\"'`")
    if m := re.fullmatch(r"#([0-9a-fA-F]{6})", text):
        h = m.group(1)
        rgb = (int(h[0:2], 16) / 255, int(h[2:4], 16) / 255, int(h[4:6], 16) / 255)
        return Paint(rgb, (1.0, 1.0), expr)
    number = r"\s*([\d.]+)\s*"
    if m := re.fullmatch(rf"rgba\({number},{number},{number},(.+)\)", text):
        rgb = (int(m.group(1)) / 255, int(m.group(2)) / 255, int(m.group(3)) / 255)
        alpha = m.group(4).strip()
        if re.fullmatch(r"[\d.]+", alpha):
            return Paint(rgb, (float(alpha), float(alpha)), expr)
        if a := re.fullmatch(rf"\$\{{{number}\+{number}\*\s*pulse\s*\}}", alpha):
            base, gain = float(a.group(1)), float(a.group(2))
            return Paint(rgb, (base + gain * pulse[0], base + gain * pulse[1]), expr)
    raise AssertionError(f"render.js paints with {expr!r}: tests/test_palette.py cannot read it")


def _assignment(code: str, prop: str, after: str = "") -> str:
    """The right-hand side of the first ``ctx.<prop> = ...;`` in ``code`` after ``after``."""
    start = code.index(after) if after else 0
    match = re.compile(rf"ctx\.{prop}\s*=\s*([^;]+);").search(code, start)
    assert match, f"no ctx.{prop} = ... after {after!r} in render.js"
    return match.group(1).strip()


def _branches(expr: str) -> tuple[str, str]:
    """``cond ? a : b`` as (a, b); an expression without ``?`` as (expr, expr)."""
    if m := re.fullmatch(r"[^?]+\?([^:]+):(.+)", expr):
        return m.group(1).strip(), m.group(2).strip()
    return expr, expr


def palette(src: str | None = None) -> Palette:
    """The palette of render.js (of ``src``, render.js's text, if given)."""
    return _palette(RENDER_JS.read_text() if src is None else src)


@cache
def _palette(src: str) -> Palette:
    colours = _colours(src)
    cells, goals, robot, label = (
        _function(src, n) for n in ("drawCells", "drawGoals", "drawRobot", "drawGoalLabel")
    )
    scene = _function(src, "drawScene")

    # drawCells: ch === "#" ? wall : ch === "~" ? slow : fast
    rule = _assignment(cells, "fillStyle")
    m = re.fullmatch(
        r'ch === "#"\s*\?\s*(\S+)\s*:\s*ch === "~"\s*\?\s*(\S+)\s*:\s*(\S+)', rule.strip()
    )
    assert m, f"drawCells fills cells with {rule!r}: update tests/test_palette.py"
    wall, slow, fast = (_paint(e, colours) for e in m.groups())
    tint = re.search(r"if \(own\) \{\s*ctx\.fillStyle\s*=\s*([^;]+);", cells)

    own_ring, other_ring = (
        _paint(e, colours) for e in _branches(_assignment(goals, "strokeStyle"))
    )
    widths = _branches(_assignment(goals, "lineWidth"))

    # drawRobot: the halo first (inside `if (t < flashUntil)`), then the body (after
    # roundRect), its outline, and the arrow heads
    p = re.search(r"const pulse = still \? ([\d.]+) : ([\d.]+) \+ ([\d.]+) \* Math\.sin", robot)
    assert p, "drawRobot's halo pulse is not `still ? k : a + b * Math.sin(...)` any more"
    still, mid, swing = (float(g) for g in p.groups())
    pulse = (min(still, mid - swing), max(still, mid + swing))
    halo = _paint(_assignment(robot, "fillStyle", "flashUntil) {"), colours, pulse)
    bar = robot[robot.index("roundRect(") :]  # the body, its outline, the arrow heads
    fills = re.findall(r"ctx\.fillStyle\s*=\s*([^;]+);", bar)
    strokes = re.findall(r"ctx\.strokeStyle\s*=\s*([^;]+);", bar)
    assert len(fills) == 2, f"drawRobot's body and arrow heads: {fills}"
    assert len(strokes) == 1, f"drawRobot's outline: {strokes}"
    blocked, body = (_paint(e, colours) for e in _branches(fills[0]))
    outline = _paint(strokes[0], colours)
    arrows = _paint(fills[1], colours)
    label_fills = re.findall(r"ctx\.fillStyle\s*=\s*([^;]+);", label)
    assert len(label_fills) == 2, f"drawGoalLabel's box and text: {label_fills}"
    label_box, label_text = (_paint(e, colours) for e in label_fills)
    return Palette(
        fast=fast,
        slow=slow,
        wall=wall,
        own_tint=_paint(tint.group(1), colours) if tint else None,
        own_ring=own_ring,
        other_ring=other_ring,
        ring_widths=widths,
        goal_label="drawGoalLabel(ctx, scene)" in scene,
        label_box=label_box,
        label_text=label_text,
        robot=body,
        blocked=blocked,
        outline=outline,
        arrows=arrows,
        halo=halo,
    )


# --- the pairs ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Pair:
    """Two things a participant must tell apart; ``ratio`` their contrast under a vision."""

    name: str
    ratio: Callable[[str], float]
    shows: Callable[[str], str]  # the colours compared, for the failure message


def _plain(name: str, a: Paint, b: Paint) -> Pair:
    return Pair(
        name,
        lambda v: contrast(a.rgb, b.rgb, v),
        lambda v: (
            f"{a.source} vs {b.source}, seen as "
            f"{_hex(simulate(a.rgb, v))} vs {_hex(simulate(b.rgb, v))}"
        ),
    )


def _robot_on(name: str, body: Paint, outline: Paint, under: Paint | RGB) -> Pair:
    """The robot is a filled bar with an outline: its edge shows against the cell if
    either the outline or (where the outline is like the cell) the body contrasts."""
    rgb = under.rgb if isinstance(under, Paint) else under
    source = under.source if isinstance(under, Paint) else _hex(under)

    def ratio(v: str) -> float:
        return max(contrast(body.rgb, rgb, v), contrast(outline.rgb, rgb, v))

    return Pair(
        name,
        ratio,
        lambda v: (
            f"body {body.source} {contrast(body.rgb, rgb, v):.2f}:1, outline "
            f"{outline.source} {contrast(outline.rgb, rgb, v):.2f}:1 against {source}"
        ),
    )


def _goals_by_colour_only(p: Palette) -> bool:
    """The own goal's ring differs from the others' only by its colour: same width, and
    no "your goal" label (the cell's tint is a colour too)."""
    return p.ring_widths[0] == p.ring_widths[1] and not p.goal_label


def checked_pairs(p: Palette | None = None) -> list[Pair]:
    """The pairs that must reach 3:1 under every vision."""
    p = p or palette()
    pairs = [
        _plain("fast cell vs slow cell", p.fast, p.slow),
        _plain("slow cell vs wall", p.slow, p.wall),
        _plain("fast cell vs wall", p.fast, p.wall),
        _robot_on("robot vs fast cell", p.robot, p.outline, p.fast),
        _robot_on("robot vs slow cell", p.robot, p.outline, p.slow),
        _robot_on("robot vs wall", p.robot, p.outline, p.wall),
        _plain("own goal ring vs fast cell", p.own_ring, p.fast),
    ]
    if p.own_tint is not None:
        # drawCells tints the whole own goal cell, whatever it is, and drawGoals draws the
        # ring inside that cell (test_the_own_goal_ring_lies_on_its_tint): the ring is seen
        # on the tint, never on a bare slow cell, so that pair is only reported (no orange
        # reaches 3:1 against both white and a mid green that itself is 3:1 from white)
        pairs.append(_plain("own goal ring vs its cell's tint", p.own_ring, p.own_tint))
    else:
        pairs.append(_plain("own goal ring vs slow cell", p.own_ring, p.slow))
    if _goals_by_colour_only(p):
        pairs.append(_plain("own goal ring vs other goals' ring", p.own_ring, p.other_ring))
    for alpha in sorted(set(p.halo.alpha)):  # the robot stays visible in its halo
        for cell in (p.fast, p.slow):
            under = over(p.halo.rgb, alpha, cell.rgb)
            name = f"robot vs the switch halo (alpha {alpha:.2f}) on {_cell_name(p, cell)}"
            pairs.append(_robot_on(name, p.robot, p.outline, under))
    return pairs


def reported_pairs() -> list[Pair]:
    """Pairs printed by ``python tests/test_palette.py`` but not held to 3:1: each has
    another cue (the text "The system switched the robot to ...", the own goal's width
    and label, a blocked move's shake, the slow cells' hatching) or is to be ignored."""
    p = palette()
    pairs = [
        _plain("own goal ring vs other goals' ring", p.own_ring, p.other_ring),
        _plain("own goal ring vs slow cell (drawn on its tint)", p.own_ring, p.slow),
        _plain("other goals' ring vs fast cell", p.other_ring, p.fast),
        _plain("other goals' ring vs slow cell", p.other_ring, p.slow),
        _plain("robot's arrow heads vs its body", p.arrows, p.robot),
        # text, 11 px bold and up: WCAG asks 4.5:1 below 18.66 px bold (cells under 85 px)
        _plain('"your goal" label: text vs its box', p.label_text, p.label_box),
        _plain("robot's body vs its outline", p.robot, p.outline),
        _robot_on("blocked robot (shake) vs fast cell", p.blocked, p.outline, p.fast),
        _robot_on("blocked robot (shake) vs slow cell", p.blocked, p.outline, p.slow),
        _robot_on("blocked robot (shake) vs wall", p.blocked, p.outline, p.wall),
    ]
    for alpha in sorted(set(p.halo.alpha)):
        for cell in (p.fast, p.slow):
            under = Paint(over(p.halo.rgb, alpha, cell.rgb), (1.0, 1.0), f"halo {alpha:.2f}")
            name = f"switch halo (alpha {alpha:.2f}) vs {_cell_name(p, cell)}"
            pairs.append(_plain(name, under, cell))
    return pairs


def _cell_name(p: Palette, cell: Paint) -> str:
    return "fast cell" if cell is p.fast else "slow cell"


def _failing(pairs: list[Pair], vision: str) -> list[str]:
    return [
        f"  {pair.name}: {pair.ratio(vision):.2f}:1 ({pair.shows(vision)})"
        for pair in pairs
        if pair.ratio(vision) < MIN_CONTRAST
    ]


@pytest.mark.parametrize("vision", list(VISIONS))
def test_the_pairs_to_tell_apart_have_3_to_1_contrast(vision: str) -> None:
    failing = _failing(checked_pairs(), vision)
    assert not failing, (
        f"under {vision}, static/game/render.js's colours are below {MIN_CONTRAST}:1 for:\n"
        + "\n".join(failing)
    )


def test_render_js_is_read_as_drawn() -> None:
    """The parse found what the game draws (a refactor of render.js that moves a colour
    must fail here rather than check the wrong one)."""
    p = palette()
    for paint in (p.fast, p.slow, p.wall, p.own_ring, p.other_ring, p.robot, p.outline):
        assert paint.alpha == (1.0, 1.0), paint
    assert p.halo.alpha[0] < p.halo.alpha[1] <= 1.0, p.halo
    # the own goal is told from the others by more than colour (else its pair is checked)
    assert any(pair.name == "own goal ring vs other goals' ring" for pair in checked_pairs()) == (
        _goals_by_colour_only(p)
    )


def test_the_own_goal_ring_lies_on_its_tint() -> None:
    """The own goal's ring (radius and half its line width) stays inside its cell at every
    cell size from MIN_CELL up, so it is drawn on the cell's tint only."""
    src = RENDER_JS.read_text()
    goals = _function(src, "drawGoals")
    radius = re.search(r"ctx\.arc\(cx, cy, c \* ([\d.]+),", goals)
    width = re.fullmatch(r"Math\.max\(([\d.]+), c \* ([\d.]+)\)", palette().ring_widths[0])
    min_cell = re.search(r"export const MIN_CELL = (\d+);", src)
    changed = "drawGoals' ring or MIN_CELL changed: update tests/test_palette.py"
    assert radius, changed
    assert width, changed
    assert min_cell, changed
    r, w_min, w_gain = float(radius.group(1)), float(width.group(1)), float(width.group(2))
    for c in range(int(min_cell.group(1)), 200):
        assert r * c + max(w_min, w_gain * c) / 2 < c / 2, f"the ring leaves a {c} px cell"


def test_a_colour_changed_to_a_failing_one_is_caught() -> None:
    """render.js with its walls painted like its fast cells fails fast vs wall; with the
    robot's outline (a literal in drawRobot) painted like a wall, robot vs wall."""
    src = RENDER_JS.read_text()
    fast, wall = _colours(src)["fast"], _colours(src)["wall"]
    walls_like_fast = re.sub(r'(\bwall:\s*)"[^"]+"', rf'\g<1>"{fast}"', src, count=1)
    failing = "\n".join(_failing(checked_pairs(palette(walls_like_fast)), "normal"))
    assert "fast cell vs wall: 1.00:1" in failing, failing

    robot = _function(src, "drawRobot")
    outline = re.search(r"ctx\.strokeStyle\s*=\s*([^;]+);", robot[robot.index("roundRect(") :])
    assert outline is not None
    repainted = robot.replace(outline.group(0), f'ctx.strokeStyle = "{wall}";')
    p = palette(src.replace(robot, repainted))
    assert p.outline.rgb == p.wall.rgb
    failing = "\n".join(_failing(checked_pairs(p), "normal"))
    assert re.search(r"robot vs wall: \d\.\d\d:1 \(body", failing), failing


_COLOUR_LITERAL = re.compile(r"#[0-9a-fA-F]{3,8}\b|rgba?\([^)]*\)")


def test_the_replay_board_paints_with_the_games_palette() -> None:
    """static/admin/board.js draws through render.js's drawScene and writes no colour of
    its own but its MARKS (the start cell, the path), none of which is a colour the game
    paints: so the replay checked here is the palette checked above (the old board kept
    a copy of the drawing with the old greens and blues)."""
    src = BOARD_JS.read_text()
    imported = re.search(r'import \{([^}]*)\} from "\.\./game/render\.js";', src)
    assert imported, "board.js does not import the game's renderer"
    assert "drawScene" in imported.group(1).split(", ")
    assert re.search(r"\bdrawScene\(this\.ctx,", src), "board.js does not draw with drawScene"
    marks = re.search(r"export const MARKS = Object\.freeze\(\{(.*?)\}\);", src, re.S)
    assert marks, "board.js has no `export const MARKS = Object.freeze({...})`"
    outside = src[: marks.start()] + src[marks.end() :]
    assert not _COLOUR_LITERAL.findall(outside), "board.js paints a colour outside MARKS"
    game = {c.lower() for c in _colours(RENDER_JS.read_text()).values()}
    for name, colour in re.findall(r'(\w+):\s*"([^"]+)"', marks.group(1)):
        assert colour.lower() not in game, f"the board's {name} mark looks like the game's {colour}"


def test_the_simulation_is_the_matrices_in_linear_rgb() -> None:
    """A primary comes out as its matrix column (clipped), decoded to linear light; white
    and black stay (each row sums to 1); WCAG's example: #777 on white is 4.48:1."""
    for vision, matrix in VISIONS.items():
        assert contrast((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), vision) == pytest.approx(21.0, 1e-3)
        if matrix is None:
            continue
        for i, primary in enumerate([(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]):
            seen = [_decode(c) for c in simulate(primary, vision)]
            column = [min(1.0, max(0.0, row[i])) for row in matrix]
            assert seen == pytest.approx(column, abs=1e-9), (vision, primary)
    grey = (0x77 / 255,) * 3
    assert contrast(grey, (1.0, 1.0, 1.0)) == pytest.approx(4.48, abs=0.01)
    # red and green, far apart in hue, come close for a dichromat: the reason for the test
    red, green = (0.8, 0.2, 0.2), (0.2, 0.6, 0.2)
    for vision in ("protanopia", "deuteranopia"):
        r, g = simulate(red, vision), simulate(green, vision)
        assert abs(r[0] - g[0]) + abs(r[1] - g[1]) < abs(red[0] - green[0]) + abs(red[1] - green[1])


def report() -> str:
    """Every pair's ratios, per vision; "*" marks one below 3:1 that the test checks."""
    lines = [f"{'pair':<58}" + "".join(f"{v:>14}" for v in VISIONS)]
    for title, pairs, strict in (
        ("checked (>= 3:1)", checked_pairs(), True),
        ("reported only", reported_pairs(), False),
    ):
        lines.append(f"-- {title}")
        for pair in pairs:
            cells = []
            for v in VISIONS:
                r = pair.ratio(v)
                cells.append(f"{r:>12.2f}{' *' if strict and r < MIN_CONTRAST else '  '}")
            lines.append(f"{pair.name:<58}" + "".join(cells))
    return "\n".join(lines)


if __name__ == "__main__":
    print(report())
