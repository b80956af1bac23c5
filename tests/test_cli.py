"""`assistlab simulate`: arguments, errors, outputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.cli import main
from server.engine.families import FAMILIES
from server.engine.features import DEFAULT_FEATURES, FEATURES, default_features
from server.engine.featureset import FeatureSet

SMALL = ["--map", "tiny", "--rounds", "2", "--episodes", "4", "--no-progress"]


def _fail(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err  # one line: what was wrong and what is valid
    return lines[0]


def test_unknown_population_lists_the_valid_ones(capsys: pytest.CaptureFixture[str]) -> None:
    line = _fail(capsys, ["simulate", "--population", "grumpy"])
    assert "grumpy" in line
    for name in ("boltzmann", "stubborn", "adaptive", "confused", "contextual", "module:Class"):
        assert name in line


def test_unknown_map_lists_the_bundled_ones(capsys: pytest.CaptureFixture[str]) -> None:
    line = _fail(capsys, ["simulate", "--map", "atlantis"])
    for name in ("open", "corridors", "swamps", "maze"):
        assert name in line


def test_malformed_map_file_names_line_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("; name: bad\nS..1\n.x..\n")
    line = _fail(capsys, ["simulate", "--map", str(bad)])
    assert "3:2" in line
    assert "x" in line


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--rounds", "0"], "--rounds"),
        (["--episodes", "many"], "--episodes"),
        (["--horizon", "5"], "--horizon"),
        (["--seed", "-3"], "--seed must be an integer >= 0"),
        (["--practice-episodes", "-1"], "--practice-episodes"),
        (["--memory", "4"], "--memory"),
        (["--heuristic", "magic"], "takeover"),
        (["--conditions", "direct,magic"], "magic"),
        (["--population", "tests.helpers.plugins:NotAUser"], "begin_trial"),
        (["--population", "no.such.module:Thing"], "cannot load"),
        (["--user-param", "rho"], "KEY=VALUE"),
        (["--population", "stubborn", "--user-param", "rho=2"], "rho"),
        (["--population", "stubborn", "--user-param", "colour=1"], "colour"),
        (["--json", "/no/such/dir/out.json"], "does not exist"),
        (["--json", "/tmp"], "is a directory"),
        (["--plot", "/proc/no/x.png"], "--plot"),
        (["--map", "/tmp"], "is a directory, not a map file"),
        (["--population", "stubborn", "--user-param", "beta=0.5"], "soft values do not exist"),
        (["--population", "stubborn", "--user-param", "beta=true"], "must be a number"),
        (["--population", "tests.helpers.plugins:ReturnsText"], "act() must return an input"),
        (["--population", "tests.helpers.plugins:Crashes"], "RuntimeError: broken plug-in"),
        (["--features", "rotate,grumpy"], "unknown feature 'grumpy'; valid: accept_best,"),
        (["--features", "rotate,,fight"], "--features: empty item"),
        (["--features", "fight_x_u[j=1"], "unbalanced '['"),
        (["--features", "fight_x_u[u=sideways]"], "u may be left, right, up, down, rotate"),
        (["--features", "fight_x_u[j=3]", "--memory", "2"], "memory k = 2"),
        (["--features", "no.such.module:f"], "cannot load feature"),
        (["--features", "tests.engine.engine_plugins:NOT_A_FEATURE"], "is not callable"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert needle in _fail(capsys, ["simulate", *argv])


def test_json_has_one_row_per_round_per_condition(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    assert main(["simulate", *SMALL, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "learned" in table
    assert "95% CI" in table
    data = json.loads(out.read_text())
    for cond in ("direct", "timeopt", "prior", "learned"):
        rows = data[cond]
        assert [r["round"] for r in rows] == [0, 1]
        for r in rows:
            for key in (
                "episodes",
                "user_cost_mean",
                "inputs_mean",
                "time_mean",
                "fights_mean",
                "success_rate",
            ):
                assert isinstance(r[key], int | float), key
            lo, hi = r["user_cost_ci95"]
            assert lo <= r["user_cost_mean"] <= hi
            assert r["episodes"] == 4
    assert all("heldout_nll" in r for r in data["learned"])
    assert data["meta"]["config"]["map"] == "tiny"


def test_features_take_names_families_and_module_functions(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    spec = (
        " rotate, fight_x_u[j=1..2,u=rotate],fight_x_since,"
        "tests.engine.engine_plugins:ROTATE_AGAIN,tests.engine.engine_plugins:rotate_again"
    )
    argv = ["simulate", *SMALL, "--memory", "2", "--features", spec, "--json", str(out)]
    assert main(argv) == 0
    data = json.loads(out.read_text())
    expected = [
        "rotate",
        "fight_x_u[j=1,u=rotate]",
        "fight_x_u[j=2,u=rotate]",
        "fight_x_since[n=0]",  # n + 1 <= k: at k = 2, n is 0 or 1
        "fight_x_since[n=1]",
        "tests.engine.engine_plugins:ROTATE_AGAIN",
        "tests.engine.engine_plugins:rotate_again",
    ]
    assert data["meta"]["config"]["features"]["names"] == expected
    assert data["meta"]["config"]["features"]["memory"] == 2
    assert sorted(data["learned"][-1]["fit"]["theta"]) == sorted(expected)  # fit on them


def test_features_default_to_the_default_features(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    assert main(["simulate", *SMALL, "--json", str(out)]) == 0
    config = json.loads(out.read_text())["meta"]["config"]["features"]
    assert config["names"] == list(DEFAULT_FEATURES)
    assert config["memory"] == FeatureSet().memory


def test_features_lists_every_feature_and_family(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["features"]) == 0
    out = capsys.readouterr().out
    for name, feature in FEATURES.items():
        assert f"  {name} " in out
        assert feature.doc in out
    for family in FAMILIES.values():
        assert f"  {family.name}: {family.doc}" in out
        for param in family.params:
            assert f"      {param.name}: {', '.join(param.values)}" in out
    for k in (1, 2, 3):
        assert f"  k = {k}: {', '.join(default_features(k))}" in out
    assert "[last_u]" in out  # repeat reads the last input


def test_same_seed_same_json(tmp_path: Path) -> None:
    a, b, c = (tmp_path / f"{n}.json" for n in "abc")
    argv = ["simulate", *SMALL, "--population", "confused", "--trials-per-participant", "2"]
    main([*argv, "--seed", "3", "--json", str(a)])
    main([*argv, "--seed", "3", "--json", str(b)])
    main([*argv, "--seed", "4", "--json", str(c)])
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_plugin_population_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "cost.png"
    argv = [
        "simulate",
        *SMALL,
        "--population",
        "tests.helpers.plugins:AlwaysRotateOnSwitch",
        "--user-param",
        'label="x"',
        "--plot",
        str(png),
        "--conditions",
        "direct,timeopt",
    ]
    assert main(argv) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "timeopt" in out
    assert "learned" not in out.split("last round")[0].split("\n", 3)[3]


def test_progress_bar_goes_to_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    main(["simulate", "--map", "tiny", "--rounds", "1", "--episodes", "2"])
    captured = capsys.readouterr()
    assert "[" in captured.err
    assert "round 0 learned" in captured.err
    assert "round 0 learned" not in captured.out


def test_report_prints_markdown_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    main(["simulate", *SMALL, "--json", str(out)])
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    md = capsys.readouterr().out
    assert md.startswith(
        "| population | map | setup | features | direct | timeopt | prior | learned | "
        "learned - direct (paired) | learned / direct | learned / timeopt | learned fights |"
    )
    label = "11 + fight_x_u x3 + fight_x_mode x2 + fight_x_dist x5"
    assert f"| stubborn | tiny | H=2, k=3, takeover | {label} |" in md
    assert "learned held-out NLL" in md
    assert "oracle" not in md  # no run had one
    # with the owner's oracle: its column and the share of its gain learned captured
    owner = tmp_path / "owner.json"
    main(["simulate", *SMALL, "--population", "owner", "--oracle", "--json", str(owner)])
    capsys.readouterr()
    assert main(["report", str(out), str(owner)]) == 0
    md = capsys.readouterr().out
    head, rule, stub_row, owner_row = md.splitlines()[:4]
    assert head.endswith("| learned / timeopt | oracle gain | learned fights |")
    cols = [c.strip() for c in head.strip("|").split("|")]
    cells = [c.strip() for c in owner_row.strip("|").split("|")]
    assert len(cells) == len(cols) == rule.count("---")
    assert cells[0] == "owner"
    assert cells[cols.index("oracle")]
    data = json.loads(owner.read_text())
    last = {c: data[c][-1]["user_cost_mean"] for c in ("direct", "timeopt", "learned", "oracle")}
    room = min(last["direct"], last["timeopt"]) - last["oracle"]
    gain = cells[cols.index("oracle gain")]
    if room > 0:
        want = (min(last["direct"], last["timeopt"]) - last["learned"]) / room
        assert gain == f"{want:.0%}"
    else:
        assert gain == "no gain to take"
    assert [c.strip() for c in stub_row.strip("|").split("|")][cols.index("oracle")] == ""


def test_report_refuses_other_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.json"
    bad.write_text("[1, 2]")
    assert "not a file written by" in _fail(capsys, ["report", str(bad)])
    assert "cannot read" in _fail(capsys, ["report", str(tmp_path / "missing.json")])


def test_plugin_module_with_a_syntax_error_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "broken_users.py").write_text("def broken(:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    line = _fail(capsys, ["simulate", "--population", "broken_users:Anything"])
    assert "SyntaxError" in line
    assert "boltzmann" in line


def test_simulate_oracle_needs_a_population_with_a_rule(capsys: pytest.CaptureFixture[str]) -> None:
    line = _fail(capsys, ["simulate", *SMALL, "--population", "boltzmann", "--oracle"])
    assert "--oracle: population 'boltzmann' has no switch rule" in line
    assert "switch_response" in line


@pytest.mark.parametrize("population", ["modal", "weary", "homing", "contextual"])
def test_simulate_oracle_prints_the_share_of_the_gain(
    population: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    args = ["simulate", "--map", "maze", "--rounds", "2", "--episodes", "6", "--no-progress"]
    assert main([*args, "--population", population, "--oracle", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    line = next(x for x in printed.splitlines() if x.startswith("oracle gain: "))
    data = json.loads(out.read_text())
    last = {c: data[c][-1]["user_cost_mean"] for c in ("direct", "timeopt", "learned", "oracle")}
    room = min(last["direct"], last["timeopt"]) - last["oracle"]
    if room > 0:
        want = f"{(min(last['direct'], last['timeopt']) - last['learned']) / room:.0%}"
    else:
        want = "no gain to take"
    assert line.startswith(f"oracle gain: {want} (")
    assert main([*args, "--population", population]) == 0
    assert "oracle gain" not in capsys.readouterr().out  # no oracle, no line
