"""docs/protocol.md against server/study/protocol.py (the datasette rule, for the socket).

A client is written from docs/protocol.md alone, so its tables must say exactly what the
models and enums do: the frame types and their fields, the listed values and defaults of
those fields, the error codes, the close codes, the limits (which are settings), and an
example whose frames the server would accept and could have sent. Each failure names the
table or row to fix, and what the code has instead.
"""

from __future__ import annotations

import json
import re
import types
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from server.config import Settings
from server.engine.maps import parse_map
from server.study import protocol
from server.study.protocol import Close, ErrorCode, FrameError, MapInfo, State

DOC_PATH = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
DOC = DOC_PATH.read_text()
DOC_NAME = "docs/protocol.md"

# State fields the "`state` fields:" list has no bullet for yet (the frame table names
# them; the list does not say what they are). Take each out when the list gets it.
STATE_FIELDS_WITHOUT_AN_ENTRY: frozenset[str] = frozenset()


def _frame_type(model: type[BaseModel]) -> str:
    """The ``type`` a frame model carries: its ``Literal`` annotation's one value."""
    (value,) = get_args(model.model_fields["type"].annotation)
    return str(value)


def _union_members(annotation: Any) -> tuple[Any, ...]:
    if get_origin(annotation) is Annotated:
        annotation = get_args(annotation)[0]
    return get_args(annotation)


CLIENT_MODELS: dict[str, type[BaseModel]] = {
    _frame_type(m): m for m in _union_members(protocol.ClientFrame)
}
SERVER_MODELS: dict[str, type[BaseModel]] = {
    _frame_type(m): m for m in _union_members(protocol.ServerFrame)
}
MODELS = {**CLIENT_MODELS, **SERVER_MODELS}


# --- reading the markdown ---------------------------------------------------------------


def _code_end(text: str, start: int) -> int:
    """The index of the backtick closing the code span opened at ``start``."""
    end = text.find("`", start + 1)
    assert end > 0, f"{DOC_NAME}: an unclosed backtick in {text!r}"
    return end


def _cells(line: str) -> list[str]:
    """A table row's cells; a ``|`` inside a code span does not split."""
    cells, current, i = [], "", 0
    body = line.strip().removeprefix("|").removesuffix("|")
    while i < len(body):
        if body[i] == "`":
            end = _code_end(body, i)
            current += body[i : end + 1]
            i = end + 1
            continue
        if body[i] == "|":
            cells.append(current.strip())
            current = ""
        else:
            current += body[i]
        i += 1
    return [*cells, current.strip()]


def _table_after(anchor: str) -> list[dict[str, str]]:
    """The rows of the first table after the line starting with ``anchor`` (in the same
    section), as ``{header: cell}``."""
    lines = DOC.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(anchor)]
    assert starts, f"{DOC_NAME} has no line starting with {anchor!r}: the test reads a table there"
    i = starts[0] + 1
    while i < len(lines) and not lines[i].startswith("|"):
        assert not lines[i].startswith("#"), f"{DOC_NAME}: no table after {anchor!r}"
        i += 1
    assert i < len(lines), f"{DOC_NAME}: no table after {anchor!r}"
    header = [cell.strip("`") for cell in _cells(lines[i])]
    rows = []
    for line in lines[i + 2 :]:  # past the |---| line
        if not line.startswith("|"):
            break
        rows.append(dict(zip(header, _cells(line), strict=True)))
    return rows


def _closing_paren(text: str, start: int) -> int:
    """The index of the ``)`` matching the ``(`` at ``start`` (code spans skipped)."""
    depth, i = 0, start
    while i < len(text):
        if text[i] == "`":
            i = _code_end(text, i)
        elif text[i] == "(":
            depth += 1
        elif text[i] == ")":
            depth -= 1
            if depth == 0:
                return i
        i += 1
    raise AssertionError(f"{DOC_NAME}: an unclosed parenthesis in {text!r}")


@dataclass(frozen=True)
class Named:
    """A field a row names: a code span outside parentheses, and the parenthesised text
    right after it (its type, values, default), if any."""

    name: str
    detail: str


def _named_fields(cell: str) -> list[Named]:
    """The fields a frame row names. ``key`` (``left``, ``right``, ...) names ``key``;
    the code spans inside the parentheses are its values, not fields."""
    out: list[Named] = []
    i = 0
    while i < len(cell):
        if cell[i] == "(":
            i = _closing_paren(cell, i) + 1
            continue
        if cell[i] != "`":
            i += 1
            continue
        end = _code_end(cell, i)
        name, i = cell[i + 1 : end], end + 1
        while i < len(cell) and cell[i] == " ":
            i += 1
        detail = ""
        if i < len(cell) and cell[i] == "(":
            close = _closing_paren(cell, i)
            detail, i = cell[i + 1 : close], close + 1
        out.append(Named(name, detail))
    return out


def _code_spans(text: str) -> list[str]:
    return re.findall(r"`([^`]*)`", text)


def _clauses(text: str) -> Iterator[str]:
    """``text`` split at ``;``, ``:`` and ``.`` followed by a space, outside parentheses
    and code spans: the clauses of a bullet of the ``state`` fields list."""
    start, i = 0, 0
    while i < len(text):
        if text[i] == "`":
            i = _code_end(text, i) + 1
            continue
        if text[i] == "(":
            i = _closing_paren(text, i) + 1
            continue
        if text[i] in ";:." and text[i + 1 : i + 2] in (" ", ""):
            yield text[start:i].strip()
            start = i + 1
        i += 1
    yield text[start:].strip()


def _defined_names(bullet: str) -> list[str]:
    """The field names a bullet defines: the run of code spans that opens a clause
    (```x`, `y`, `mode`: ...``), when they are lower-case identifiers."""
    names = []
    for clause in _clauses(bullet):
        match = re.match(r"(`[^`]+`(?:(?:, | and )`[^`]+`)*)", clause)
        if match:
            names += [n for n in _code_spans(match.group(1)) if re.fullmatch(r"[a-z_]\w*", n)]
    return names


def _state_bullets() -> list[str]:
    """The bullets under "`state` fields:", each joined onto one line."""
    section = DOC.split("\n`state` fields:\n", 1)
    assert len(section) == 2, f"{DOC_NAME} has no '`state` fields:' list"
    bullets: list[str] = []
    for line in section[1].split("\n## ", 1)[0].splitlines():
        if line.startswith("- "):
            bullets.append(line[2:])
        elif line.startswith("  ") and bullets:
            bullets[-1] += " " + line.strip()
    return bullets


@dataclass(frozen=True)
class ExampleFrame:
    direction: str  # ">" client to server, "<" server to client
    text: str


def _example_frames() -> list[ExampleFrame]:
    """The frames of the ``## Example`` block: ``> `` sends, ``< `` receives, indented
    lines continue the frame above."""
    section = DOC.split("\n## Example\n", 1)
    assert len(section) == 2, f"{DOC_NAME} has no '## Example' section"
    match = re.search(r"```\w*\n(.*?)```", section[1], re.S)
    assert match, f"{DOC_NAME}: the '## Example' section has no code block"
    frames: list[ExampleFrame] = []
    for line in match.group(1).splitlines():
        if line[:2] in ("> ", "< "):
            frames.append(ExampleFrame(line[0], line[2:].strip()))
        elif line.strip():
            assert frames, f"{DOC_NAME} example: {line!r} continues no frame"
            assert line.startswith(" "), (
                f"{DOC_NAME} example: {line!r} is not '> ', '< ' or indented"
            )
            frames[-1] = ExampleFrame(frames[-1].direction, f"{frames[-1].text} {line.strip()}")
    assert frames, f"{DOC_NAME}: the example has no frames ('> ' or '< ' lines)"
    return frames


def _without_elisions(text: str) -> str:
    """The frame's JSON with its ``...`` elisions removed: a bare ``...`` (an elided
    member or element) is dropped with its comma; ``"9f2c..."`` is a string already and
    stays (a shortened id or token is still an id or token)."""
    kept = re.sub(
        r'"(?:[^"\\]|\\.)*"|\.\.\.', lambda m: "" if m.group() == "..." else m.group(), text
    )
    kept = re.sub(r",\s*(?=[\]}])", "", kept)
    kept = re.sub(r"(?<=[\[{])\s*,", "", kept)
    return re.sub(r",\s*,", ",", kept)


# --- types of the model fields ----------------------------------------------------------


def _literal_values(annotation: Any) -> tuple[str, ...] | None:
    """The values of a ``Literal`` annotation (also inside ``Annotated`` or ``| None``)."""
    origin = get_origin(annotation)
    if origin is Literal:
        return tuple(str(v) for v in get_args(annotation))
    if origin is Annotated:
        return _literal_values(get_args(annotation)[0])
    if origin in (Union, types.UnionType):
        for arg in get_args(annotation):
            values = _literal_values(arg)
            if values is not None:
                return values
    return None


def _default(field: FieldInfo) -> Any:
    return field.get_default(call_default_factory=True)


# --- the frame tables -------------------------------------------------------------------

FRAME_TABLES = {"Client to server:": CLIENT_MODELS, "Server to client:": SERVER_MODELS}


def _rows(anchor: str) -> dict[str, dict[str, str]]:
    rows = {}
    for row in _table_after(anchor):
        (frame_type,) = _code_spans(row["type"]) or [row["type"]]
        assert frame_type not in rows, f"{DOC_NAME} '{anchor}' lists `{frame_type}` twice"
        rows[frame_type] = row
    return rows


@pytest.mark.parametrize("anchor", FRAME_TABLES)
def test_the_frame_tables_list_exactly_the_models(anchor: str) -> None:
    documented = set(_rows(anchor))
    models = FRAME_TABLES[anchor]
    unknown = sorted(documented - set(models))
    assert not unknown, (
        f"{DOC_NAME} '{anchor}' lists frame types {unknown} that server/study/protocol.py "
        f"has no model for (models: {sorted(models)}): drop the rows or add the models"
    )
    missing = sorted(set(models) - documented)
    assert not missing, (
        f"{DOC_NAME} '{anchor}' has no row for {missing} "
        f"({', '.join(models[t].__name__ for t in missing)} in server/study/protocol.py): "
        "add a row with its fields and meaning"
    )


def test_the_client_types_are_the_client_frame_models() -> None:
    assert set(protocol.CLIENT_TYPES) == set(CLIENT_MODELS), (
        f"protocol.CLIENT_TYPES {protocol.CLIENT_TYPES} and the ClientFrame union "
        f"{sorted(CLIENT_MODELS)} disagree: parse_client_frame would refuse a frame it has "
        "a model for, or the reverse"
    )


def _frame_rows() -> list[Any]:
    return [
        pytest.param(anchor, frame_type, row, id=frame_type)
        for anchor in FRAME_TABLES
        for frame_type, row in _rows(anchor).items()
    ]


@pytest.mark.parametrize(("anchor", "frame_type", "row"), _frame_rows())
def test_each_frame_row_names_exactly_the_model_fields(
    anchor: str, frame_type: str, row: dict[str, str]
) -> None:
    model = MODELS.get(frame_type)
    assert model is not None, f"no model for `{frame_type}`: see the frame table test"
    documented = [named.name for named in _named_fields(row["fields"])]
    declared = set(model.model_fields) - {"type"}
    missing = sorted(declared - set(documented))
    assert not missing, (
        f"{DOC_NAME} '{anchor}' row `{frame_type}`: add the fields {missing} "
        f"({model.__name__} declares them), each in backticks with its type"
    )
    unknown = sorted(set(documented) - declared)
    assert not unknown, (
        f"{DOC_NAME} '{anchor}' row `{frame_type}` names {unknown}, which {model.__name__} "
        f"does not declare (it has {sorted(declared)}): fix the names, or put values in "
        "parentheses after their field"
    )


@pytest.mark.parametrize(("anchor", "frame_type", "row"), _frame_rows())
def test_the_values_and_defaults_in_a_frame_row_are_the_model_s(
    anchor: str, frame_type: str, row: dict[str, str]
) -> None:
    """``key`` (``left``, ...): the field's ``Literal`` values; ``default X``: its
    default (as JSON); ``required``: no default."""
    model = MODELS.get(frame_type)
    assert model is not None, f"no model for `{frame_type}`: see the frame table test"
    where = f"{DOC_NAME} '{anchor}' row `{frame_type}`, field `{{}}`"
    for named in _named_fields(row["fields"]):
        field = model.model_fields.get(named.name)
        if field is None or not named.detail:
            continue  # an unknown field fails the test above
        values = _literal_values(field.annotation)
        if values is not None:
            listed = _code_spans(named.detail)
            assert sorted(listed) == sorted(values), (
                f"{where.format(named.name)} lists the values {listed}; "
                f"{model.__name__}.{named.name} allows exactly {list(values)}"
            )
        default = re.search(r"\bdefault (`[^`]*`|[^\s,;)]+)", named.detail)
        if default:
            shown = json.loads(default.group(1).strip("`"))
            assert not field.is_required(), (
                f"{where.format(named.name)} says default {default.group(1)}; "
                f"{model.__name__}.{named.name} has none (it is required)"
            )
            assert _default(field) == shown, (
                f"{where.format(named.name)} says default {default.group(1)}; "
                f"{model.__name__}.{named.name} has {_default(field)!r}"
            )
        if re.search(r"\brequired\b", named.detail):
            assert field.is_required(), (
                f"{where.format(named.name)} says required; {model.__name__}.{named.name} "
                f"defaults to {_default(field)!r}"
            )


def test_the_state_fields_list_covers_the_state_and_map_models() -> None:
    """Each bullet defines fields (``x``, ``y``, ``mode``: ...); the ``map`` bullet
    defines :class:`MapInfo`'s."""
    state_names: list[str] = []
    map_names: list[str] = []
    for bullet in _state_bullets():
        names = _defined_names(bullet)
        if names[:1] == ["map"]:
            state_names.append("map")
            map_names += names[1:]
        else:
            state_names += names
    declared = set(State.model_fields) - {"type"}
    unknown = sorted(set(state_names) - declared)
    assert not unknown, (
        f"{DOC_NAME} '`state` fields:' describes {unknown}, which State does not declare: "
        "fix the names"
    )
    without = declared - set(state_names)
    new_gaps = sorted(without - STATE_FIELDS_WITHOUT_AN_ENTRY)
    assert not new_gaps, (
        f"{DOC_NAME} '`state` fields:' has no entry for {new_gaps}: add a bullet saying "
        "what each is"
    )
    closed = sorted(STATE_FIELDS_WITHOUT_AN_ENTRY - without)
    assert not closed, (
        f"{DOC_NAME} '`state` fields:' now describes {closed}: take them out of "
        f"STATE_FIELDS_WITHOUT_AN_ENTRY in {__file__}"
    )
    assert sorted(map_names) == sorted(MapInfo.model_fields), (
        f"{DOC_NAME} '`state` fields:' describes the map's {map_names}; MapInfo has "
        f"{list(MapInfo.model_fields)}: make the `map` bullet name exactly those"
    )


# --- errors, close codes, limits --------------------------------------------------------


def test_the_error_table_lists_exactly_the_error_codes() -> None:
    rows = _table_after("## Errors")
    documented = [span for row in rows for span in _code_spans(row["code"])]
    assert len(documented) == len(set(documented)), f"{DOC_NAME} '## Errors' repeats a code"
    codes = {code.value for code in ErrorCode}
    assert not set(documented) - codes, (
        f"{DOC_NAME} '## Errors' lists {sorted(set(documented) - codes)}, which are not "
        "ErrorCode values in server/study/protocol.py: drop or rename the rows"
    )
    assert not codes - set(documented), (
        f"{DOC_NAME} '## Errors' has no row for the ErrorCode values "
        f"{sorted(codes - set(documented))}: add them (when they are sent, their effect)"
    )


def test_the_close_code_table_lists_exactly_the_close_codes() -> None:
    rows = _table_after("Close codes:")
    documented = {(int(row["code"]), row["name"].strip("`")) for row in rows}
    codes = {(int(close), close.name) for close in Close}
    assert documented == codes, (
        f"{DOC_NAME} 'Close codes:' has {sorted(documented - codes)} that Close lacks and "
        f"lacks {sorted(codes - documented)} (code, name) that Close has: make the table "
        "server/study/protocol.py's Close, code and name"
    )


def test_every_close_code_and_error_code_in_the_text_exists() -> None:
    """Prose and tables say "close 4401", "closed with **4409**", "`error` `seq_gap`"."""
    closes = {int(close) for close in Close}
    for number in re.findall(r"\bclose[sd]?(?: with)? \**(\d{4})\b", DOC):
        assert int(number) in closes, (
            f"{DOC_NAME} names close code {number}, which is not in Close "
            f"({sorted(closes)}): fix the number or add it to Close"
        )
    codes = {code.value for code in ErrorCode}
    for code in re.findall(r"`error` `(\w+)`", DOC):
        assert code in codes, f"{DOC_NAME} names `error` `{code}`, which is not an ErrorCode"


def _as_number(text: str) -> float:
    return float(text.replace(" ", "").replace(",", ""))


def test_the_limits_table_names_settings_with_their_defaults() -> None:
    rows = _table_after("Limits, each a setting")
    named = [row for row in rows if row["limit"].startswith("`")]
    assert named, f"{DOC_NAME}: the limits table names no setting"
    for row in named:
        name = _code_spans(row["limit"])[0]
        field = Settings.model_fields.get(name)
        assert field is not None, (
            f"{DOC_NAME} limits table: `{name}` is not a setting in server/config.py "
            "Settings: fix the name (the table is of settings)"
        )
        assert _as_number(row["default"]) == field.default, (
            f"{DOC_NAME} limits table: `{name}` shows default {row['default']}; "
            f"server/config.py has {field.default}"
        )


def test_the_defaults_of_settings_named_in_the_text_are_the_code_s() -> None:
    """ "within `hello_timeout_seconds` (default 5 s)": the number is the default."""
    found = re.findall(r"`(\w+)` \(default (-?[\d.]+)", DOC)
    settings = [(name, shown) for name, shown in found if name in Settings.model_fields]
    assert settings, f"{DOC_NAME}: expected '`setting` (default N ...)' in the text"
    for name, shown in settings:
        default = Settings.model_fields[name].default
        assert float(shown) == default, (
            f"{DOC_NAME} says `{name}` (default {shown}); server/config.py has {default}"
        )


@pytest.mark.parametrize(
    "phrase",
    [
        f"at most {protocol.MAX_DEPTH} levels deep",
        f"deeper than {protocol.MAX_DEPTH} levels",
        "within ±2^53" if protocol.MAX_INT == 2**53 else f"within ±{protocol.MAX_INT}",
        f"string of at most {protocol.MAX_ID} characters",
    ],
)
def test_the_parsing_bounds_are_the_module_s(phrase: str) -> None:
    assert phrase in DOC, (
        f"{DOC_NAME} should say {phrase!r} (server/study/protocol.py MAX_DEPTH, MAX_INT, "
        "MAX_ID): fix the number in the doc"
    )


# --- the example ------------------------------------------------------------------------


def _example() -> list[tuple[ExampleFrame, dict[str, Any]]]:
    out = []
    for frame in _example_frames():
        text = _without_elisions(frame.text)
        try:
            out.append((frame, json.loads(text)))
        except json.JSONDecodeError as exc:
            raise AssertionError(
                f"{DOC_NAME} example frame is not JSON once its '...' are removed: {exc}: {text}"
            ) from None
    return out


def _unknown_keys(obj: dict[str, Any], model: type[BaseModel]) -> list[str]:
    return sorted(set(obj) - set(model.model_fields))


def test_every_client_frame_of_the_example_parses() -> None:
    for frame, obj in _example():
        if frame.direction != ">":
            continue
        try:
            parsed = protocol.parse_client_frame(json.dumps(obj))
        except FrameError as exc:
            raise AssertionError(
                f"{DOC_NAME} example: the server refuses {frame.text} with `{exc.code.value}`: "
                f"{exc}"
            ) from None
        unknown = _unknown_keys(obj, type(parsed))
        assert not unknown, (
            f"{DOC_NAME} example: {frame.text} has {unknown}, which {type(parsed).__name__} "
            "does not declare (the server would ignore them)"
        )


def test_every_server_frame_of_the_example_is_one_the_server_sends() -> None:
    """It validates against its model, has no field the model lacks, and is exactly what
    ``protocol.encode`` sends for that model (null fields left out)."""
    for frame, obj in _example():
        if frame.direction != "<":
            continue
        model = SERVER_MODELS.get(str(obj.get("type")))
        assert model is not None, (
            f"{DOC_NAME} example: {frame.text} has no server frame type ({sorted(SERVER_MODELS)})"
        )
        unknown = _unknown_keys(obj, model)
        if model is State and isinstance(obj.get("map"), dict):
            unknown += [f"map.{k}" for k in _unknown_keys(obj["map"], MapInfo)]
        assert not unknown, (
            f"{DOC_NAME} example: {frame.text} has {unknown}, which {model.__name__} "
            "does not declare"
        )
        parsed = model.model_validate_json(json.dumps(obj))
        sent = json.loads(protocol.encode(parsed))  # type: ignore[arg-type]
        assert sent == obj, (
            f"{DOC_NAME} example: {frame.text} is not what the server sends for it; "
            f"encode() gives {json.dumps(sent)}"
        )


def test_the_example_is_one_conversation() -> None:
    """Keys name the episode of the last ``state``; each ``step`` and ``ack`` answers a
    key that was sent."""
    episode, sent = None, set()
    for frame, obj in _example():
        kind = obj.get("type")
        if kind == "state":
            episode = obj.get("episode")
        elif kind == "key":
            assert obj["episode"] == episode, (
                f"{DOC_NAME} example: {frame.text} names an episode the last state did not "
                f"({episode!r})"
            )
            sent.add((obj["episode"], obj["seq"]))
        elif kind in ("step", "ack"):
            assert (obj["episode"], obj["seq"]) in sent, (
                f"{DOC_NAME} example: {frame.text} answers a key the example never sent"
            )


def test_the_example_map_is_a_map_the_server_could_send() -> None:
    """Its rows parse as a map file whose size, goals and start are the state's."""
    for _, obj in _example():
        if obj.get("type") != "state" or obj.get("finished"):
            continue
        info = obj["map"]
        grid = parse_map("\n".join(info["rows"]), name=info["name"], source="protocol.md")
        assert (grid.width, grid.height) == (info["width"], info["height"])
        assert [list(goal) for goal in grid.goals] == info["goals"]
        if obj["t"] == 0:
            assert (*grid.start, "HV"[grid.start_mode]) == (obj["x"], obj["y"], obj["mode"])


def test_a_finished_state_sends_the_fields_its_row_says() -> None:
    """The ``state`` row: ``finished``, ``trials``; unless finished: the rest."""
    fields = _rows("Server to client:")["state"]["fields"]
    always, found, _ = fields.partition("unless finished:")
    assert found, f"{DOC_NAME} row `state` no longer says 'unless finished:': update this test"
    documented = {named.name for named in _named_fields(always)}
    sent = set(json.loads(protocol.encode(State(finished=True, trials=1)))) - {"type"}
    assert sent == documented, (
        f"{DOC_NAME} row `state`: a finished state sends {sorted(sent)}, the row says "
        f"{sorted(documented)}"
    )


@pytest.mark.parametrize(
    "frame",
    [
        protocol.StepFrame(
            episode="0f" * 16,
            seq=0,
            effect="moved",
            action="keep",
            x=3,
            y=-1,
            mode="H",
            done=False,
            reached=False,
        ),
        protocol.StepFrame(
            episode="épisode",
            seq=2**53,
            effect="rotated",
            action="switch",
            x=0,
            y=12,
            mode="V",
            done=True,
            reached=True,
        ),
        protocol.StepFrame(
            episode="planned",
            seq=4,
            effect="moved",
            action="switch",
            x=3,
            y=2,
            mode="V",
            done=False,
            reached=False,
            plan={"left": "keep", "right": "switch", "rotate": "keep"},
        ),
        protocol.StepFrame(
            episode="planned",
            seq=5,
            effect="blocked",
            action="keep",
            x=3,
            y=2,
            mode="V",
            done=False,
            reached=False,
            plan={},
        ),
        protocol.Ack(episode="0f" * 16, seq=17),
        protocol.Ack(episode='a"b\\c', seq=0),
    ],
)
def test_the_fast_encoding_of_steps_and_acks_is_pydantic_s_text(frame: Any) -> None:
    # The game writes the two frames sent for every key without a model (step_text,
    # ack_text); what a client receives must not change by a byte.
    fast = (
        protocol.step_text(**frame.model_dump(exclude={"type"}))
        if isinstance(frame, protocol.StepFrame)
        else protocol.ack_text(**frame.model_dump(exclude={"type"}))
    )
    assert protocol.encode(fast) == frame.model_dump_json(exclude_none=True)


@hypothesis_settings(max_examples=300, deadline=None)
@given(
    episode=st.text(min_size=1, max_size=40),
    seq=st.integers(0, 2**53),
    effect=st.sampled_from(["moved", "wrong_axis", "blocked", "rotated"]),
    action=st.sampled_from(["keep", "switch"]),
    x=st.integers(-(2**31), 2**31),
    y=st.integers(-(2**31), 2**31),
    mode=st.sampled_from(["H", "V"]),
    done=st.booleans(),
    reached=st.booleans(),
)
def test_step_text_and_ack_text_are_the_models_text_for_any_fields(
    episode: str,
    seq: int,
    effect: str,
    action: str,
    x: int,
    y: int,
    mode: str,
    done: bool,
    reached: bool,
) -> None:
    """Any episode id (quotes, backslashes, control characters, lone surrogates aside:
    pydantic cannot encode those), any sequence number and coordinates."""
    fields: dict[str, Any] = dict(
        effect=effect, action=action, x=x, y=y, mode=mode, done=done, reached=reached
    )
    step = protocol.StepFrame(episode=episode, seq=seq, **fields)
    # what a client receives of the model: encode() (no plan without planned steps)
    assert protocol.encode(protocol.step_text(episode, seq, **fields)) == protocol.encode(step)
    ack = protocol.Ack(episode=episode, seq=seq)
    assert protocol.encode(protocol.ack_text(episode, seq)) == ack.model_dump_json()
