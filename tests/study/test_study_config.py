"""The study configuration file: the demo, every kind of bad field, round trips."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.engine.assist import CONDITIONS
from server.engine.features import DEFAULT_FEATURES, default_features
from server.engine.featureset import FeatureSet
from server.engine.maps import SLOW
from server.engine.world import WorldConfig
from server.study.config import (
    Payment,
    StudyConfig,
    StudyConfigError,
    demo_study,
    load_study,
    parse_study,
)

MINIMAL = """\
id = "pilot"
name = "Pilot"
maps = ["open"]
conditions = ["direct", "learned"]
"""


def write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_demo_study() -> None:
    demo = demo_study()
    assert demo.id == "demo"
    assert demo.maps == ["open", "corridors", "swamps"]  # swamps has slow cells
    assert tuple(demo.conditions) == CONDITIONS
    assert (demo.design, demo.trials_per_participant, demo.practice_trials) == ("between", 3, 1)
    assert (demo.horizon, demo.refresh_policy, demo.assignment) == (2, "resume", "least_filled")
    assert [i.id for i in demo.survey] == ["control", "helpfulness", "frustration", "comments"]
    assert set(demo.grid_maps()) == {"open", "corridors", "swamps"}
    assert (demo.grid_maps()["swamps"].cells == SLOW).any()


def test_minimal_file_gets_the_defaults(tmp_path: Path) -> None:
    study = load_study(write(tmp_path, MINIMAL))
    assert study.design == "between"
    assert study.max_steps == WorldConfig().max_steps
    assert study.world_config().max_steps == study.max_steps
    assert [(i.id, i.kind, i.scale) for i in study.survey] == [
        ("control", "likert", 7),
        ("helpfulness", "likert", 7),
        ("frustration", "likert", 7),
        ("comments", "text", None),
    ]


def test_features_default_to_the_default_features_at_the_engine_s_memory(
    tmp_path: Path,
) -> None:
    study = load_study(write(tmp_path, MINIMAL))
    assert study.feature_memory == FeatureSet().memory
    assert study.features == ["default"]
    assert study.feature_set() == FeatureSet(names=DEFAULT_FEATURES, memory=FeatureSet().memory)


def test_features_expand_families_and_load_module_functions(tmp_path: Path) -> None:
    text = MINIMAL + (
        "feature_memory = 2\n"
        'features = ["default", "fight_x_u[j=1..2,u=left]", "rotate", '
        '"tests.engine.engine_plugins:ROTATE_AGAIN"]\n'
    )
    study = load_study(write(tmp_path, text))
    assert study.feature_set().names == (
        *default_features(2),  # "rotate" again is dropped: it is in the defaults
        "fight_x_u[j=1,u=left]",
        "fight_x_u[j=2,u=left]",
        "tests.engine.engine_plugins:ROTATE_AGAIN",
    )
    assert study.feature_set().memory == 2
    assert load_study(write(tmp_path, study.to_toml(), "again.toml")) == study


def test_demo_round_trips() -> None:
    demo = demo_study()
    assert StudyConfig.model_validate(demo.model_dump()) == demo
    assert StudyConfig.model_validate_json(demo.model_dump_json()) == demo
    assert parse_study(demo.to_toml(), source="again.toml") == demo


def test_file_round_trips(tmp_path: Path) -> None:
    study = load_study(
        write(tmp_path, MINIMAL + 'survey = []\nprolific_completion_url = "https://x.org/c?cc=1"\n')
    )
    assert study.survey == []
    assert load_study(write(tmp_path, study.to_toml(), "again.toml")) == study


def test_map_path_is_relative_to_the_study_file(tmp_path: Path) -> None:
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "mine.txt").write_text("S.1\n")
    study = load_study(write(tmp_path, MINIMAL.replace('["open"]', '["maps/mine.txt"]')))
    assert study.maps == [str((tmp_path / "maps" / "mine.txt").resolve())]
    assert list(study.grid_maps().values())[0].n_goals == 1


def bad(tmp_path: Path, text: str) -> str:
    with pytest.raises(StudyConfigError) as info:
        load_study(write(tmp_path, text))
    return str(info.value)


def test_unknown_condition(tmp_path: Path) -> None:
    message = bad(tmp_path, MINIMAL.replace('"learned"', '"magic"'))
    assert message == (
        f"{tmp_path / 'study.toml'}: conditions.1: unknown condition 'magic' "
        "(valid: direct, timeopt, prior, learned)"
    )


def test_bad_map_name(tmp_path: Path) -> None:
    message = bad(tmp_path, MINIMAL.replace('"open"', '"atlantis"'))
    assert message.startswith(f"{tmp_path / 'study.toml'}: maps.0: unknown map 'atlantis'")
    assert "corridors" in message  # lists the bundled maps


def test_map_file_with_an_error(tmp_path: Path) -> None:
    write(tmp_path, "S.1\n..x\n", "broken.txt")
    message = bad(tmp_path, MINIMAL.replace('["open"]', '["open", "broken.txt"]'))
    assert message.startswith(f"{tmp_path / 'study.toml'}: maps.1: ")
    assert f"{tmp_path / 'broken.txt'}:2:3: unknown character 'x'" in message


@pytest.mark.parametrize(
    ("extra", "field", "words"),
    [
        ("trials_per_participant = -1", "trials_per_participant", "greater than or equal to 1"),
        ("practice_trials = -2", "practice_trials", "greater than or equal to 0"),
        ("horizon = 4", "horizon", "less than or equal to 3"),
        ("feature_memory = 0", "feature_memory", "greater than or equal to 1"),
        ('features = ["rotate", "nope"]', "features.1", "unknown feature 'nope'; valid: "),
        ('features = ["fight_x_u[j=9]"]', "features.0", "j may be 1, 2, 3"),
        ('feature_memory = 1\nfeatures = ["fight_x_u[j=2]"]', "features.0", "memory k = 1"),
        ('features = ["rotate,fight"]', "features.0", "unknown feature 'rotate,fight'"),
        ('features = ["no_such_module:f"]', "features.0", "cannot load feature"),
        ("features = []", "features", "at least 1 item"),
        ('design = "mixed"', "design", "'between' or 'within'"),
        ('refresh_policy = "ignore"', "refresh_policy", "'resume'"),
        ('assignment = "random"', "assignment", "'least_filled'"),
        ('excluded_studies = ["Bad Id"]', "excluded_studies.0", "pattern"),
        ('prolific_completion_url = "prolific"', "prolific_completion_url", "pattern"),
        ("max_steps = 0", "max_steps", "greater than or equal to 1"),
        ("colour = 3", "colour", "unknown field"),
        ("[payment]\nbase_usd = -1", "payment.base_usd", "greater than or equal to 0"),
        ("[payment]\ntip = 1", "payment.tip", "unknown field"),
        ('[[survey]]\nid = "q"\nkind = "likert"\nscale = 6\nprompt = "?"', "survey.0.scale", "5"),
        ('[[survey]]\nid = "q"\nkind = "text"\nscale = 5\nprompt = "?"', "survey.0", "likert"),
        ('[[survey]]\nid = "q"\nkind = "slider"\nprompt = "?"', "survey.0.kind", "'likert'"),
    ],
)
def test_bad_field(tmp_path: Path, extra: str, field: str, words: str) -> None:
    message = bad(tmp_path, MINIMAL + extra + "\n")
    assert message.startswith(f"{tmp_path / 'study.toml'}: {field}: "), message
    assert words in message


@pytest.mark.parametrize(
    ("text", "field", "words"),
    [
        (MINIMAL.replace('id = "pilot"', 'id = "Pilot!"'), "id", "pattern"),
        (MINIMAL.replace('id = "pilot"\n', ""), "id", "required field is missing"),
        (MINIMAL.replace('["direct", "learned"]', "[]"), "conditions", "at least 1"),
        (
            MINIMAL.replace('["direct", "learned"]', '["prior", "prior"]'),
            "conditions",
            "duplicate conditions: prior",
        ),
        (MINIMAL.replace('["open"]', '["open", "open"]'), "maps", "duplicate maps: open"),
        (
            MINIMAL + 'design = "within"\ntrials_per_participant = 3\n',
            "",
            "multiple of the 2 conditions",
        ),
    ],
)
def test_bad_study(tmp_path: Path, text: str, field: str, words: str) -> None:
    message = bad(tmp_path, text)
    prefix = f"{tmp_path / 'study.toml'}: {field + ': ' if field else ''}"
    assert message.startswith(prefix), message
    assert words in message


def test_every_problem_is_reported(tmp_path: Path) -> None:
    with pytest.raises(StudyConfigError) as info:
        load_study(write(tmp_path, MINIMAL + "horizon = 9\npractice_trials = -1\n"))
    assert [loc for loc, _ in info.value.problems] == ["practice_trials", "horizon"]


def test_toml_syntax_error_names_line_and_column(tmp_path: Path) -> None:
    with pytest.raises(StudyConfigError) as info:
        load_study(write(tmp_path, MINIMAL + "horizon = = 2\n"))
    assert (info.value.line, info.value.column) == (5, 11)
    assert str(info.value).startswith(f"{tmp_path / 'study.toml'}:5:11: invalid TOML: ")


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(StudyConfigError, match="absent.toml: cannot read the study file"):
        load_study(tmp_path / "absent.toml")


def test_study_config_error_is_a_value_error() -> None:
    assert issubclass(StudyConfigError, ValueError)


@pytest.mark.parametrize(
    ("user_cost", "bonus"),
    [(200.0, 0.0), (180.0, 0.0), (130.0, 0.5), (50.0, 1.0), (0.0, 1.0)],
)
def test_bonus_formula(user_cost: float, bonus: float) -> None:
    payment = Payment(base_usd=1.5, bonus_per_point_usd=0.01, bonus_cap_usd=1.0, reference_cost=180)
    assert payment.bonus_usd(user_cost) == bonus


@pytest.mark.parametrize("policy", ["resume", "restart_trial", "exclude"])
def test_every_refresh_policy_loads(tmp_path: Path, policy: str) -> None:
    path = tmp_path / "s.toml"
    path.write_text(MINIMAL + f'refresh_policy = "{policy}"\n')
    assert load_study(path).refresh_policy == policy


def test_an_unknown_refresh_policy_names_the_valid_ones(tmp_path: Path) -> None:
    message = bad(tmp_path, MINIMAL + 'refresh_policy = "reload"\n')
    assert "refresh_policy" in message
    for policy in ("resume", "restart_trial", "exclude"):
        assert policy in message


SURVEY_ITEM = '\n[[survey]]\nid = "switches"\nkind = "likert"\nprompt = "The switches helped."\n'


def test_a_survey_item_can_be_asked_only_under_some_conditions(tmp_path: Path) -> None:
    study = load_study(
        write(tmp_path, MINIMAL + SURVEY_ITEM + 'conditions = ["learned", "timeopt"]\n')
    )
    assert study.survey[0].conditions == ["learned", "timeopt"]
    assert study.survey_for("direct") == []
    assert [i.id for i in study.survey_for("learned")] == ["switches"]
    assert [i.id for i in study.survey_for("direct,learned")] == ["switches"]  # within
    assert [i.id for i in study.survey_for(None)] == ["switches"]  # no condition yet
    assert load_study(write(tmp_path, study.to_toml(), "again.toml")) == study
    # the default survey: the item on the switches only where the robot can switch
    default = load_study(write(tmp_path, MINIMAL, "default.toml"))
    assert [i.id for i in default.survey_for("direct")] == ["control", "frustration", "comments"]
    assert [i.id for i in default.survey_for("learned")] == [
        "control",
        "helpfulness",
        "frustration",
        "comments",
    ]


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ('conditions = ["magic"]', "unknown condition 'magic' (valid: direct, timeopt"),
        ("conditions = []", "conditions: name at least one condition, or leave it out"),
        ('conditions = "learned"', "survey.0.conditions: input should be a valid list"),
    ],
)
def test_a_survey_item_s_bad_conditions_are_named(tmp_path: Path, line: str, words: str) -> None:
    message = bad(tmp_path, MINIMAL + SURVEY_ITEM + line + "\n")
    assert message.startswith(f"{tmp_path / 'study.toml'}: survey.0"), message
    assert words in message


def test_the_consent_table_round_trips_and_names_bad_values(tmp_path: Path) -> None:
    text = MINIMAL + '\n[consent]\nminutes = 20\nresearcher = "A. Researcher"\n'
    study = load_study(write(tmp_path, text))
    assert (study.consent.minutes, study.consent.researcher) == (20, "A. Researcher")
    assert study.consent.contact is None
    assert load_study(write(tmp_path, study.to_toml(), "again.toml")) == study
    assert load_study(write(tmp_path, MINIMAL, "plain.toml")).consent.minutes == 10
    for line, words in (
        ("minutes = 0", "consent.minutes: input should be greater than or equal to 1"),
        ('researcher = ""', "consent.researcher: string should have at least 1 character"),
        ('email = "x@y.org"', "consent.email: unknown field"),
    ):
        message = bad(tmp_path, MINIMAL + f"\n[consent]\n{line}\n")
        assert words in message, message
