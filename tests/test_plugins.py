"""Plug-ins from entry points (server/plugins.py): the assistlab.features and
assistlab.users groups, the example lab package of docs/engine.md, clashes and broken
plug-ins. Packages are "installed" by writing a ``*.dist-info`` folder on sys.path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import tomllib
from collections.abc import Callable, Iterator
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest

from server import plugins
from server.cli import main
from server.engine import UserModel, World, load_map, soft_values
from server.engine.families import FAMILIES, expand_features
from server.engine.features import DEFAULT_FEATURES, FEATURES
from server.engine.featureset import FeatureSet
from server.engine.history import encode_step, push_context
from server.engine.users import POPULATIONS, StubbornUser, resolve_population
from server.engine.world import KEEP, LEFT, MOVED, RIGHT, SWITCH
from server.plugins import FEATURE_GROUP, USER_GROUP, PluginError, load_plugins, plugin_of
from server.study.config import StudyConfigError, parse_study

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs" / "examples" / "labfeatures"
MOD = "tests.engine.engine_plugins"
STUDY = 'id = "lab"\nname = "Lab"\nmaps = ["tiny"]\nconditions = ["learned"]\n'
SMALL = ["--map", "tiny", "--rounds", "1", "--episodes", "2", "--no-progress"]

Install = Callable[[str, str, dict[str, dict[str, str]]], Path]


@pytest.fixture
def install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Install]:
    """``install(name, version, {group: {entry point: "module:attr"}})`` puts a
    distribution's metadata on sys.path; the registries are restored afterwards."""
    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setattr(plugins, "_installed", None)
    monkeypatch.setattr(plugins, "_installed_error", None)
    saved = [(reg, dict(reg)) for reg in (FEATURES, FAMILIES, POPULATIONS, plugins._registered)]
    modules = set(sys.modules)

    def put(name: str, version: str, groups: dict[str, dict[str, str]]) -> Path:
        info = site / f"{name}-{version}.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
        lines = []
        for group, eps in groups.items():
            lines += [f"[{group}]", *(f"{k} = {v}" for k, v in eps.items()), ""]
        (info / "entry_points.txt").write_text("\n".join(lines))
        return info

    try:
        yield put
    finally:
        for reg, old in saved:
            reg.clear()
            reg.update(old)  # type: ignore[attr-defined]
        for name in set(sys.modules) - modules:
            if name.split(".")[0] == "labfeatures":
                del sys.modules[name]


def _installed() -> list[EntryPoint]:
    return [ep for group in (FEATURE_GROUP, USER_GROUP) for ep in entry_points(group=group)]


def _features_at(
    names: tuple[str, ...], steps: list[tuple[int, int, int]]
) -> set[tuple[float, ...]]:
    """The rows F[g, :] (one per goal, as a set) of the single feature in ``names`` at
    the tiny map's start, after ``steps`` (input, effect, robot action), oldest first."""
    world = World(load_map("tiny"))
    model = UserModel(world, soft_values(world, beta=3.0), features=FeatureSet(names=names))
    ctx = 0
    for u, effect, action in steps:
        ctx = push_context(ctx, encode_step(u, effect, action), model.memory)
    f = model.bound_features.compute(world.start_state, ctx, False)[:, :, 0]
    return {tuple(row) for row in f.tolist()}


ROTATE_ONLY = {(0.0, 0.0, 0.0, 0.0, 1.0)}
NOTHING = {(0.0, 0.0, 0.0, 0.0, 0.0)}


def test_the_example_lab_package_works_as_docs_engine_md_says(
    install: Install,
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    install(project["name"], project["version"], project["entry-points"])
    monkeypatch.syspath_prepend(str(EXAMPLE))  # as `pip install docs/examples/labfeatures`
    loaded = load_plugins()
    assert {(p.group, p.name) for p in loaded} == {
        (FEATURE_GROUP, "fight_in_a_run"),
        (USER_GROUP, "runner"),
    }
    assert plugin_of(FEATURE_GROUP, "fight_in_a_run").distribution == "labfeatures 0.1.0"  # type: ignore[union-attr]
    assert FEATURES["fight_in_a_run"].uses == frozenset({"pending", "u@1", "u@2"})
    assert resolve_population("runner").__name__ == "RunnerUser"
    # the feature on hand-built histories: a switch after two LEFTs, after LEFT, RIGHT
    run = [(LEFT, MOVED, KEEP), (LEFT, MOVED, SWITCH)]
    assert _features_at(("fight_in_a_run",), run) == ROTATE_ONLY
    other = [(LEFT, MOVED, KEEP), (RIGHT, MOVED, SWITCH)]
    assert _features_at(("fight_in_a_run",), other) == NOTHING
    no_switch = [(LEFT, MOVED, KEEP), (LEFT, MOVED, KEEP)]
    assert _features_at(("fight_in_a_run",), no_switch) == NOTHING
    # a study file names it...
    study = parse_study(STUDY + 'features = ["default", "fight_in_a_run"]\n', source="s.toml")
    assert study.feature_set().names == (*DEFAULT_FEATURES, "fight_in_a_run")
    # ...and so does simulate, with the population
    out = tmp_path / "r.json"
    argv = ["simulate", *SMALL, "--population", "runner", "--features", "default,fight_in_a_run"]
    assert main([*argv, "--json", str(out)]) == 0
    config = json.loads(out.read_text())["meta"]["config"]
    assert config["features"]["names"] == [*DEFAULT_FEATURES, "fight_in_a_run"]
    assert config["population"] == "runner"
    # the page quotes the package's code and pyproject.toml as they are...
    text = (ROOT / "docs" / "engine.md").read_text()
    blocks = [b.split("```", 1)[0] for b in text.split("```python\n")[1:]]
    source = (EXAMPLE / "labfeatures" / "__init__.py").read_text()
    assert [b for b in blocks if "def fight_in_a_run(" in b][0] in source
    toml = [textwrap.dedent(b.split("```", 1)[0]) for b in text.split("```toml\n")[1:]]
    assert [b for b in toml if "assistlab.features" in b][0] in (
        EXAMPLE / "pyproject.toml"
    ).read_text()
    # ...and the two tests it shows run from the page itself
    for test in (
        "test_fight_in_a_run_sees_two_equal_keys_before_a_switch",
        "test_runner_undoes_a_switch_after_two_equal_keys",
    ):
        (code,) = [b for b in blocks if f"def {test}()" in b]
        namespace: dict[str, object] = {}
        exec(compile(code, f"docs/engine.md:{test}", "exec"), namespace)
        namespace[test]()  # type: ignore[operator]
    capsys.readouterr()
    assert main(["features"]) == 0
    listing = capsys.readouterr().out
    assert "fight_in_a_run" in listing
    assert "(plug-in, labfeatures 0.1.0)" in listing


def test_a_feature_entry_point_may_name_a_function_a_feature_or_a_family(
    install: Install,
) -> None:
    install(
        "kinds",
        "2.0",
        {
            FEATURE_GROUP: {
                "bare": f"{MOD}:rotate_again",
                "declared": f"{MOD}:rotate_after_left",
                "again": f"{MOD}:ROTATE_AGAIN",
                "after_input": f"{MOD}:ROTATE_AFTER",
            },
            USER_GROUP: {"lab_greedy": f"{MOD}:GreedyUser"},
        },
    )
    load_plugins()
    assert FEATURES["bare"].uses is None  # a function without `uses` reads "any"
    assert FEATURES["declared"].uses == frozenset({"u@1"})  # its `uses` attribute
    assert FEATURES["again"].uses == frozenset({"u@1"})  # the Feature's own
    assert FAMILIES["after_input"].name == "after_input"  # under the entry point's name
    names = expand_features(["bare", "declared", "again", "after_input[u=left]"], 2)
    assert names == ("bare", "declared", "again", "after_input[u=left]")
    FeatureSet(names=names)
    assert expand_features(["after_input"], 2) == tuple(
        f"after_input[u={u}]" for u in ("left", "right", "up", "down", "rotate")
    )
    assert _features_at(("after_input[u=left]",), [(LEFT, MOVED, KEEP)]) == ROTATE_ONLY
    assert _features_at(("after_input[u=up]",), [(LEFT, MOVED, KEEP)]) == NOTHING
    assert resolve_population("lab_greedy").__name__ == "GreedyUser"
    assert load_plugins() == load_plugins(_installed())  # once; the same again is no clash


def test_a_clash_with_a_built_in_is_refused_naming_the_distribution(
    install: Install, capsys: pytest.CaptureFixture[str]
) -> None:
    rotate, stubborn = FEATURES["rotate"], POPULATIONS["stubborn"]
    install(
        "badlab",
        "1.0",
        {
            FEATURE_GROUP: {
                "rotate": f"{MOD}:rotate_again",
                "fight_x_u": f"{MOD}:ROTATE_AFTER",
                "default": f"{MOD}:rotate_again",
                "fine": f"{MOD}:rotate_again",
            },
            USER_GROUP: {"stubborn": f"{MOD}:GreedyUser"},
        },
    )
    with pytest.raises(PluginError) as info:
        load_plugins()
    message = str(info.value)
    for words in (
        "plug-in rotate = 'tests.engine.engine_plugins:rotate_again' (assistlab.features) "
        "of badlab 1.0 refused: its name clashes with the feature 'rotate'",
        "clashes with the feature family 'fight_x_u'",
        "clashes with the word 'default'",
        "plug-in stubborn = 'tests.engine.engine_plugins:GreedyUser' (assistlab.users) of "
        "badlab 1.0 refused: its name clashes with the population 'stubborn'",
    ):
        assert words in message
    assert FEATURES["rotate"] is rotate  # never replaced
    assert POPULATIONS["stubborn"] is stubborn is StubbornUser
    assert FAMILIES["fight_x_u"].params[0].name == "j"
    assert "fine" in FEATURES  # the others are registered
    for argv in (["simulate", *SMALL], ["features"]):  # the CLI stops with the same line
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1
        assert "badlab 1.0 refused" in err[0]


def test_a_broken_plugin_is_refused_with_its_reason(install: Install) -> None:
    install(
        "brokenlab",
        "0.3",
        {
            FEATURE_GROUP: {
                "missing": "no_such_module_of_a_lab:f",
                "number": f"{MOD}:NOT_A_FEATURE",
                "bad-name": f"{MOD}:rotate_again",
            },
            USER_GROUP: {"not_a_user": f"{MOD}:NotAUser", "no_attr": f"{MOD}:Nobody"},
        },
    )
    with pytest.raises(PluginError) as info:
        load_plugins()
    message = str(info.value)
    assert (
        "plug-in missing = 'no_such_module_of_a_lab:f' (assistlab.features) of brokenlab 0.3 "
        "refused: cannot import 'no_such_module_of_a_lab:f' (ModuleNotFoundError" in message
    )
    assert "number = 'tests.engine.engine_plugins:NOT_A_FEATURE'" in message
    assert "it is a int, not a Feature, a feature family or a function" in message
    assert "bad-name" in message
    assert "letters, digits and underscores" in message
    assert "not_a_user" in message
    assert "begin_trial, act, end_trial" in message
    assert "no_attr" in message
    assert "AttributeError" in message
    assert not {"missing", "number", "bad-name"} & set(FEATURES)
    assert not {"not_a_user", "no_attr"} & set(POPULATIONS)
    with pytest.raises(PluginError) as again:  # later calls: the same error, not silence
        load_plugins()
    assert str(again.value) == message
    # a study file that reads the installed plug-ins says why, with the field
    with pytest.raises(StudyConfigError) as study_info:
        parse_study(STUDY, source="s.toml")
    assert "s.toml: features.0: plug-in missing" in str(study_info.value)


def test_two_distributions_with_one_name_the_second_is_refused(install: Install) -> None:
    install("alab", "1.0", {FEATURE_GROUP: {"twice": f"{MOD}:rotate_again"}})
    install("blab", "1.0", {FEATURE_GROUP: {"twice": f"{MOD}:rotate_after_left"}})
    with pytest.raises(PluginError) as info:
        load_plugins()
    first, second = sorted(_installed(), key=lambda ep: ep.dist.name)  # type: ignore[union-attr]
    message = str(info.value)
    assert "clashes with the plug-in twice" in message
    winner = plugin_of(FEATURE_GROUP, "twice")
    assert winner is not None
    assert winner.distribution in message  # the message names both distributions
    assert message.count("lab 1.0") == 2
    assert {first.dist.name, second.dist.name} == {"alab", "blab"}  # type: ignore[union-attr]


def test_a_new_process_reading_a_study_file_registers_the_plugins(
    install: Install, tmp_path: Path
) -> None:
    """What the trainer's spawned fit does: it validates the study file, which names a
    plug-in, with nothing registered yet."""
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    info = install(project["name"], project["version"], project["entry-points"])
    study = tmp_path / "study.toml"
    study.write_text(STUDY + 'features = ["fight_in_a_run"]\n')
    code = (
        "import sys; from pathlib import Path; from server.study.config import load_study; "
        "print(load_study(Path(sys.argv[1])).feature_set().names)"
    )
    path = os.pathsep.join([str(info.parent), str(EXAMPLE), str(ROOT)])
    result = subprocess.run(
        [sys.executable, "-c", code, str(study)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env={**os.environ, "PYTHONPATH": path},
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "('fight_in_a_run',)"


def test_the_app_factory_loads_them_and_version_0_records_a_plug_in(
    install: Install, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.config import Settings
    from server.db import make_engine, session_factory, upgrade
    from server.study.models.training import ModelVersion

    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    install(project["name"], project["version"], project["entry-points"])
    monkeypatch.syspath_prepend(str(EXAMPLE))
    study = tmp_path / "study.toml"
    study.write_text(STUDY + 'features = ["default", "fight_in_a_run"]\n')
    url = f"sqlite:///{tmp_path / 'app.db'}"
    upgrade(url)
    settings = Settings(env="test", study_file=study, database_url=url, trainer="off")
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").status_code == 200
    assert plugin_of(USER_GROUP, "runner") is not None  # both groups, users too
    engine = make_engine(url)
    try:
        with session_factory(engine)() as s:
            v0 = s.get(ModelVersion, ("lab", 0))
            assert v0 is not None
            assert v0.features == [*DEFAULT_FEATURES, "fight_in_a_run"]
    finally:
        engine.dispose()


def test_the_app_factory_refuses_to_start_with_a_refused_plugin(
    install: Install, tmp_path: Path
) -> None:
    from server.app import create_app
    from server.config import Settings

    install("badlab", "1.0", {USER_GROUP: {"boltzmann": f"{MOD}:GreedyUser"}})
    settings = Settings(env="test", study_file=None, database_url=f"sqlite:///{tmp_path}/a.db")
    with pytest.raises(PluginError, match="badlab 1.0 refused: its name clashes with the popu"):
        create_app(settings)
