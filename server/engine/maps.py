"""Grid maps: the cell codes, the text map format, its validator and the bundled maps.

A map is a ``(height, width)`` grid of cell codes indexed ``cells[y, x]``: ``x`` is the
column from the left, ``y`` the row from the top (UP decreases ``y``). The grid border
is implicitly a wall. The text format is documented in ``docs/maps.md``; every error
names the file, line and column it comes from.
"""

from __future__ import annotations

import hashlib
from collections import deque
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import numpy.typing as npt

FAST: int = 0
SLOW: int = 1
WALL: int = 2

MODE_H: int = 0  # the left/right keys move the robot
MODE_V: int = 1  # the up/down keys move the robot

MAX_SIZE: int = 64  # largest height and width a map may have

START_CHAR = "S"
GOAL_CHARS = "123456789"
CELL_CHARS: dict[str, int] = {".": FAST, "~": SLOW, "#": WALL, START_CHAR: FAST}
CELL_CHARS.update(dict.fromkeys(GOAL_CHARS, FAST))
MODE_NAMES: dict[str, int] = {"H": MODE_H, "V": MODE_V}
LEGEND = ". fast, ~ slow, # wall, S start, 1-9 goals"

_CODE_CHARS = {FAST: ".", SLOW: "~", WALL: "#"}
_METADATA_KEYS = ("name", "description", "mode")
_MAPDATA = "mapdata"
_PACKAGE = __name__.rpartition(".")[0]


class MapError(ValueError):
    """An invalid map or map reference.

    ``line`` and ``column`` are 1-based positions in the file (comment and blank lines
    count), or ``None`` when the problem has no single position (e.g. "no goal").
    """

    def __init__(
        self, message: str, *, source: str, line: int | None = None, column: int | None = None
    ) -> None:
        self.message = message
        self.source = source
        self.line = line
        self.column = column
        super().__init__(str(self))

    def __str__(self) -> str:
        position = "".join(f":{n}" for n in (self.line, self.column) if n is not None)
        return f"{self.source}{position}: {self.message}"


@dataclass(frozen=True, eq=False)
class GridMap:
    """An immutable, validated grid map.

    ``cells`` has shape ``(height, width)``, dtype int8, values FAST/SLOW/WALL, indexed
    ``cells[y, x]``; it is stored as a read-only copy. ``start`` and ``goals`` are
    ``(x, y)`` positions of fast cells; ``goals`` is ordered like ``goal_labels``, which
    are sorted single digits. Equality and hashing use :meth:`digest`, so two maps with
    the same layout but different names compare equal.
    """

    name: str
    cells: npt.NDArray[np.int8] = field(repr=False)
    start: tuple[int, int]
    start_mode: int
    goals: tuple[tuple[int, int], ...]
    goal_labels: tuple[str, ...]
    description: str = ""
    _digest: str = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cells = np.array(self.cells, dtype=np.int8, copy=True)
        cells.flags.writeable = False
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "start", _as_position(self.start))
        object.__setattr__(self, "goals", tuple(_as_position(g) for g in self.goals))
        object.__setattr__(self, "goal_labels", tuple(self.goal_labels))
        problem = self._structural_problem()
        if problem is not None:
            raise MapError(problem, source=self.name or "<GridMap>")
        object.__setattr__(self, "_digest", self._compute_digest())

    @property
    def height(self) -> int:
        return int(self.cells.shape[0])

    @property
    def width(self) -> int:
        return int(self.cells.shape[1])

    @property
    def n_goals(self) -> int:
        return len(self.goals)

    def digest(self) -> str:
        """SHA-256 hex digest of the layout (cells, shape, start, mode, goals and labels).

        Name and description are left out: the digest keys caches of per-map tables.
        """
        return self._digest

    def to_text(self) -> str:
        """The map in the text format; ``parse_map(m.to_text()) == m``."""
        lines = [f"; name: {self.name}"]
        if self.description:
            lines.append(f"; description: {self.description}")
        mode = "H" if self.start_mode == MODE_H else "V"
        lines.append(f"; mode: {mode}")
        grid = [[_CODE_CHARS[int(c)] for c in row] for row in self.cells]
        sx, sy = self.start
        grid[sy][sx] = START_CHAR
        for (gx, gy), label in zip(self.goals, self.goal_labels, strict=True):
            grid[gy][gx] = label
        lines.extend("".join(row) for row in grid)
        return "\n".join(lines) + "\n"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GridMap):
            return NotImplemented
        return self._digest == other._digest

    def __hash__(self) -> int:
        return hash(self._digest)

    def _structural_problem(self) -> str | None:
        """Why the fields do not form a valid map, or None (positions are unknown here)."""
        if self.cells.ndim != 2 or self.cells.size == 0:
            return f"cells must be a non-empty 2-D array, got shape {self.cells.shape}"
        if self.height > MAX_SIZE or self.width > MAX_SIZE:
            return f"map is {self.width}x{self.height}, larger than the limit {MAX_SIZE}x{MAX_SIZE}"
        if not np.isin(self.cells, (FAST, SLOW, WALL)).all():
            return "cells must hold only FAST, SLOW or WALL codes"
        if self.start_mode not in (MODE_H, MODE_V):
            return f"start_mode must be MODE_H or MODE_V, got {self.start_mode!r}"
        if "\n" in self.name or "\n" in self.description:
            return "name and description must be single lines"
        if not self.goals:
            return "the map has no goal"
        if len(self.goals) != len(self.goal_labels):
            return "goals and goal_labels differ in length"
        if any(label not in GOAL_CHARS for label in self.goal_labels):
            return f"goal labels must be single digits 1-9, got {self.goal_labels}"
        if list(self.goal_labels) != sorted(set(self.goal_labels)):
            return f"goal labels must be unique and sorted, got {self.goal_labels}"
        positions = [self.start, *self.goals]
        if len(set(positions)) != len(positions):
            return "start and goals must be distinct cells"
        for what, (x, y) in zip(["start", *self.goal_labels], positions, strict=True):
            if not (0 <= x < self.width and 0 <= y < self.height):
                return f"{what} at {(x, y)} lies outside the grid"
            if self.cells[y, x] != FAST:
                return f"{what} at {(x, y)} must be a fast cell"
        reachable = reachable_cells(self.cells, self.start)
        for label, (x, y) in zip(self.goal_labels, self.goals, strict=True):
            if not reachable[y, x]:
                return f"goal {label} at {(x, y)} is not reachable from the start"
        return None

    def _compute_digest(self) -> str:
        h = hashlib.sha256(b"assistlab-map-v1")
        h.update(np.array(self.cells.shape, dtype="<i4").tobytes())
        h.update(np.ascontiguousarray(self.cells).tobytes())
        h.update(np.array([*self.start, self.start_mode], dtype="<i4").tobytes())
        h.update(np.array(self.goals, dtype="<i4").tobytes())
        h.update("".join(self.goal_labels).encode())
        return h.hexdigest()


def reachable_cells(cells: npt.NDArray[np.int8], start: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """Boolean ``(height, width)`` mask of cells reachable from ``start`` = (x, y).

    4-neighbour breadth-first search over non-wall cells (modes do not restrict which
    cells can be reached, only how fast).
    """
    height, width = cells.shape
    seen = np.zeros((height, width), dtype=np.bool_)
    sx, sy = start
    seen[sy, sx] = True
    queue = deque([(sx, sy)])
    while queue:
        x, y = queue.popleft()
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if 0 <= nx < width and 0 <= ny < height and not seen[ny, nx]:
                if cells[ny, nx] != WALL:
                    seen[ny, nx] = True
                    queue.append((nx, ny))
    return seen


def parse_map(text: str, *, name: str | None = None, source: str = "<string>") -> GridMap:
    """Parse and validate a map in the text format (see ``docs/maps.md``).

    The map's name is its ``; name:`` metadata, else ``name``, else the stem of
    ``source``. Raises :class:`MapError` naming ``source``, line and column.
    """
    metadata: dict[str, tuple[str, int, int]] = {}  # key -> (value, line, column)
    rows: list[str] = []
    row_lines: list[int] = []

    def error(message: str, line: int | None = None, column: int | None = None) -> MapError:
        return MapError(message, source=source, line=line, column=column)

    for lineno, raw in enumerate(text.splitlines(), start=1):
        if raw.startswith(";"):
            key, sep, value = raw[1:].partition(":")
            key = key.strip().lower()
            if sep and key in _METADATA_KEYS:
                column = len(raw) - len(value.lstrip()) + 1
                metadata[key] = (value.strip(), lineno, column)
            continue
        row = raw.rstrip()
        if not row:
            continue
        for col, char in enumerate(row, start=1):
            if char not in CELL_CHARS:
                raise error(f"unknown character {char!r}; the legend is: {LEGEND}", lineno, col)
        if rows and len(row) != len(rows[0]):
            raise error(
                f"row has {len(row)} cells but the first row (line {row_lines[0]}) has "
                f"{len(rows[0])}",
                lineno,
                min(len(row), len(rows[0])) + 1,
            )
        if len(row) > MAX_SIZE:
            raise error(f"map is wider than the limit of {MAX_SIZE} cells", lineno, MAX_SIZE + 1)
        if len(rows) == MAX_SIZE:
            raise error(f"map is taller than the limit of {MAX_SIZE} rows", lineno, 1)
        rows.append(row)
        row_lines.append(lineno)

    if not rows:
        raise error("empty map: no grid rows")

    start_mode = MODE_H
    if "mode" in metadata:
        value, lineno, column = metadata["mode"]
        if value.upper() not in MODE_NAMES:
            raise error(f"bad mode {value!r}: expected H or V", lineno, column)
        start_mode = MODE_NAMES[value.upper()]

    start: tuple[int, int] | None = None
    goals: dict[str, tuple[int, int]] = {}
    for y, (row, lineno) in enumerate(zip(rows, row_lines, strict=True)):
        for x, char in enumerate(row):
            if char == START_CHAR:
                if start is not None:
                    first = f"line {row_lines[start[1]]}, column {start[0] + 1}"
                    raise error(f"more than one start S (the first is at {first})", lineno, x + 1)
                start = (x, y)
            elif char in GOAL_CHARS:
                if char in goals:
                    gx, gy = goals[char]
                    first = f"line {row_lines[gy]}, column {gx + 1}"
                    raise error(f"duplicate goal {char} (the first is at {first})", lineno, x + 1)
                goals[char] = (x, y)
    if start is None:
        raise error("no start: mark one fast cell with S")
    if not goals:
        raise error("no goal: mark at least one fast cell with a digit 1-9")

    cells = np.array([[CELL_CHARS[c] for c in row] for row in rows], dtype=np.int8)
    reachable = reachable_cells(cells, start)
    labels = tuple(sorted(goals))
    for label in labels:
        gx, gy = goals[label]
        if not reachable[gy, gx]:
            raise error(
                f"goal {label} is not reachable from the start (walls enclose it)",
                row_lines[gy],
                gx + 1,
            )

    meta_name = metadata.get("name", ("", 0, 0))[0]
    return GridMap(
        name=meta_name or (name if name is not None else _stem(source)),
        cells=cells,
        start=start,
        start_mode=start_mode,
        goals=tuple(goals[label] for label in labels),
        goal_labels=labels,
        description=metadata.get("description", ("", 0, 0))[0],
    )


def bundled_maps() -> tuple[str, ...]:
    """Sorted names of the maps shipped in ``server/engine/mapdata``."""
    folder = resources.files(_PACKAGE).joinpath(_MAPDATA)
    return tuple(sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".txt")))


def load_map(name_or_path: str) -> GridMap:
    """Load a bundled map by name (e.g. ``"maze"``) or a map file by path."""
    names = bundled_maps()
    if name_or_path in names:
        resource = resources.files(_PACKAGE).joinpath(_MAPDATA, f"{name_or_path}.txt")
        return parse_map(resource.read_text(encoding="utf-8"), source=f"{name_or_path}.txt")
    path = Path(name_or_path)
    if path.is_dir():
        raise MapError(
            f"{name_or_path!r} is a directory, not a map file; the bundled maps are "
            f"{', '.join(names)}",
            source=name_or_path,
        )
    if not path.is_file():
        raise MapError(
            f"unknown map {name_or_path!r}: the bundled maps are {', '.join(names)}; "
            "a path to a map file (.txt) is also valid",
            source=name_or_path,
        )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"cannot read map file: {exc}", source=str(path)) from exc
    return parse_map(text, source=str(path))


def _stem(source: str) -> str:
    if source.startswith("<"):
        return "map"
    return Path(source).stem or "map"


def _as_position(position: tuple[int, int]) -> tuple[int, int]:
    x, y = position
    return (int(x), int(y))
