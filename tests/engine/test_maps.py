"""Map format, validation and the bundled maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from server.engine.maps import (
    FAST,
    MAX_SIZE,
    MODE_H,
    MODE_V,
    SLOW,
    WALL,
    GridMap,
    MapError,
    bundled_maps,
    load_map,
    parse_map,
    reachable_cells,
)

EXPECTED = {
    # name: (width, height, n_goals)
    "corridors": (13, 11, 4),
    "maze": (25, 25, 5),
    "open": (9, 9, 3),
    "swamps": (15, 15, 4),
    "tiny": (4, 3, 2),
}


def test_bundled_maps_lists_the_shipped_files() -> None:
    assert bundled_maps() == tuple(sorted(EXPECTED))


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_bundled_map_loads_with_expected_shape(name: str) -> None:
    grid = load_map(name)
    width, height, n_goals = EXPECTED[name]
    assert grid.name == name
    assert grid.description
    assert (grid.width, grid.height, grid.n_goals) == (width, height, n_goals)
    assert grid.cells.shape == (height, width)
    assert grid.cells.dtype == np.int8
    assert len(grid.goal_labels) == n_goals
    assert list(grid.goal_labels) == sorted(grid.goal_labels)
    reachable = reachable_cells(grid.cells, grid.start)
    assert all(reachable[y, x] for x, y in grid.goals)
    assert grid.cells[grid.start[1], grid.start[0]] == FAST


def test_swamps_and_maze_have_slow_cells() -> None:
    assert (load_map("swamps").cells == SLOW).sum() > 30
    assert (load_map("maze").cells == SLOW).any()


def test_tiny_layout_and_coordinates() -> None:
    grid = load_map("tiny")
    # x is the column, y the row from the top; cells are indexed cells[y, x]
    assert grid.start == (0, 0)
    assert grid.goals == ((3, 0), (3, 2))
    assert grid.goal_labels == ("1", "2")
    assert grid.cells[1, 1] == WALL
    assert grid.start_mode == MODE_H


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_to_text_round_trips(name: str) -> None:
    grid = load_map(name)
    again = parse_map(grid.to_text())
    assert again == grid
    assert again.digest() == grid.digest()
    assert (again.name, again.description) == (grid.name, grid.description)
    assert np.array_equal(again.cells, grid.cells)
    assert again.to_text() == grid.to_text()


def test_metadata_mode_and_name_defaults(tmp_path: Path) -> None:
    text = "; a plain comment\n; mode: v\nS.1\n"
    assert parse_map(text).start_mode == MODE_V
    assert parse_map(text).name == "map"
    assert parse_map(text, name="given").name == "given"
    assert parse_map("; name: meta\n" + text, name="given").name == "meta"
    path = tmp_path / "my_field.txt"
    path.write_text(text, encoding="utf-8")
    loaded = load_map(str(path))
    assert loaded.name == "my_field"
    assert loaded.start_mode == MODE_V


def test_blank_lines_and_trailing_whitespace_are_ignored() -> None:
    grid = parse_map("\nS.1  \n\n...\n")
    assert (grid.width, grid.height) == (3, 2)


def _tall_map() -> str:
    rows = ["S" + "." * 3] + ["...."] * (MAX_SIZE - 1) + ["...1"]
    return "; comment\n" + "\n".join(rows) + "\n"


# (text, line, column, words the message must contain)
INVALID = {
    "unknown character": ("; c\nS.x1\n", 2, 3, ["'x'", "legend"]),
    "ragged short row": ("S..1\n...\n", 2, 4, ["3 cells", "has 4"]),
    "ragged long row": ("; c\nS..\n.1..\n", 3, 4, ["4 cells", "has 3"]),
    "no start": ("; c\n...1\n", None, None, ["no start"]),
    "two starts": ("S..1\n..S.\n", 2, 3, ["more than one start", "line 1, column 1"]),
    "no goal": ("S...\n", None, None, ["no goal"]),
    "duplicate goal": ("S.1.\n\n.1..\n", 3, 2, ["duplicate goal 1", "line 1, column 3"]),
    "unreachable goal": ("; name: x\n\nS#..\n##.1\n", 4, 4, ["goal 1", "not reachable"]),
    "bad mode": ("; mode: X\nS..1\n", 1, 9, ["bad mode 'X'", "H or V"]),
    "empty mode": ("; mode:\nS..1\n", 1, 8, ["bad mode"]),
    "empty map": ("; only comments\n\n", None, None, ["empty map"]),
    "too wide": ("S" + "." * MAX_SIZE + "1\n", 1, MAX_SIZE + 1, [f"limit of {MAX_SIZE}"]),
    "too tall": (_tall_map(), MAX_SIZE + 2, 1, [f"limit of {MAX_SIZE}"]),
}


@pytest.mark.parametrize(
    ("text", "line", "column", "words"), list(INVALID.values()), ids=list(INVALID)
)
def test_invalid_map_names_line_and_column(
    text: str, line: int | None, column: int | None, words: list[str]
) -> None:
    with pytest.raises(MapError) as info:
        parse_map(text, source="bad.txt")
    error = info.value
    assert (error.source, error.line, error.column) == ("bad.txt", line, column)
    for word in words:
        assert word in error.message
    position = "".join(f":{n}" for n in (line, column) if n is not None)
    assert str(error) == f"bad.txt{position}: {error.message}"
    assert isinstance(error, ValueError)


def test_load_map_unknown_name_lists_bundled_maps() -> None:
    with pytest.raises(MapError, match="unknown map 'nowhere'") as info:
        load_map("nowhere")
    message = str(info.value)
    for name in bundled_maps():
        assert name in message
    assert "path to a map file" in message


def test_load_map_reports_file_errors_with_the_path(tmp_path: Path) -> None:
    path = tmp_path / "broken.txt"
    path.write_text("S..1\n.?..\n", encoding="utf-8")
    with pytest.raises(MapError) as info:
        load_map(str(path))
    assert str(info.value).startswith(f"{path}:2:2: unknown character '?'")


def test_digest_is_stable_and_distinct() -> None:
    digests = {name: load_map(name).digest() for name in bundled_maps()}
    assert len(set(digests.values())) == len(digests)
    assert all(len(d) == 64 for d in digests.values())
    assert load_map("tiny").digest() == digests["tiny"]
    # pinned: a change here invalidates every cache keyed by map digest
    assert digests["tiny"] == TINY_DIGEST


TINY_DIGEST = "e6d64942a3bc8d23b2014688e61853c222f4f31aab41f197220f5e4de93e168c"


def test_digest_ignores_name_but_not_layout() -> None:
    base = parse_map("; name: a\nS.1\n")
    assert parse_map("; name: b\n; description: other\nS.1\n") == base
    assert hash(parse_map("; name: b\nS.1\n")) == hash(base)
    assert parse_map("S~1\n") != base
    assert parse_map("; mode: V\nS.1\n") != base
    assert parse_map("1.S\n") != base
    assert parse_map("S.2\n") != base
    assert len({base, parse_map("; name: c\nS.1\n")}) == 1


def test_cells_are_read_only() -> None:
    grid = load_map("tiny")
    assert not grid.cells.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        grid.cells[0, 0] = WALL


def test_constructor_copies_cells_and_validates() -> None:
    cells = np.zeros((2, 3), dtype=np.int8)
    grid = GridMap("g", cells, (0, 0), MODE_H, ((2, 1),), ("1",))
    cells[1, 2] = WALL
    assert grid.cells[1, 2] == FAST
    with pytest.raises(MapError, match="must be a fast cell"):
        GridMap("g", cells, (0, 0), MODE_H, ((2, 1),), ("1",))
    with pytest.raises(MapError, match="not reachable"):
        GridMap("g", np.array([[0, 2, 0]], dtype=np.int8), (0, 0), MODE_H, ((2, 0),), ("1",))
    with pytest.raises(MapError, match="sorted"):
        GridMap("g", np.zeros((1, 3), dtype=np.int8), (0, 0), MODE_H, ((1, 0), (2, 0)), ("2", "1"))


@st.composite
def valid_map_texts(draw: st.DrawFn) -> str:
    width = draw(st.integers(2, 8))
    height = draw(st.integers(1, 6))
    grid = [draw(st.lists(st.sampled_from(".~#"), min_size=width, max_size=width))]
    for _ in range(height - 1):
        grid.append(draw(st.lists(st.sampled_from(".~#"), min_size=width, max_size=width)))
    cells = [(x, y) for y in range(height) for x in range(width)]
    n_goals = draw(st.integers(1, min(4, len(cells) - 1)))
    chosen = draw(st.permutations(cells))[: n_goals + 1]
    labels = draw(
        st.lists(st.sampled_from("123456789"), min_size=n_goals, max_size=n_goals, unique=True)
    )
    for char, (x, y) in zip(["S", *labels], chosen, strict=True):
        grid[y][x] = char
    mode = draw(st.sampled_from("HV"))
    return f"; mode: {mode}\n" + "\n".join("".join(row) for row in grid) + "\n"


@settings(max_examples=60, deadline=None)
@given(valid_map_texts())
def test_random_maps_round_trip_or_fail_only_on_reachability(text: str) -> None:
    try:
        grid = parse_map(text)
    except MapError as error:
        failure: MapError | None = error
    else:
        failure = None
    if failure is not None:
        # random walls may enclose a goal; that is the only error a map like this can have
        assert "not reachable" in failure.message
        assume(False)
        return
    assert parse_map(grid.to_text()) == grid
    assert grid.cells.dtype == np.int8
    assert set(np.unique(grid.cells)) <= {FAST, SLOW, WALL}
