"""A study file's ``features`` reach the live trainer's model versions and the served
model (issue 12: "a feature named module:function in a study file ends up in the live
trainer's model version"), on SQLite and PostgreSQL."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from server.db import Database, session_factory
from server.engine.features import default_features
from server.engine.history import encode_step, push_context
from server.engine.world import KEEP, LEFT, MOVED, ROTATE, ROTATED
from server.study.config import load_study
from server.study.models.training import ModelVersion
from server.study.play import EngineCache, model_version_for
from server.study.repository import Repository
from server.study.service import ensure_study
from server.training.synthetic import fill_study
from server.training.trainer import Trainer

PLUGIN = "tests.engine.engine_plugins:ROTATE_AGAIN"
FAMILY_MEMBER = "fight_x_since[n=1]"

STUDY = f"""
id = "features-test"
name = "A study with its own features"
maps = ["open"]
conditions = ["learned"]
trials_per_participant = 3
practice_trials = 1
feature_memory = 2
features = ["default", "{FAMILY_MEMBER}", "{PLUGIN}"]

[training]
every_episodes = 10
min_steps = 100
include_bots = true
"""


def test_a_module_function_in_the_study_file_is_in_the_trainer_s_model_version(
    tmp_path: Path, db_url: str, engine: sa.Engine
) -> None:
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    study = load_study(path)
    names = [*default_features(2), FAMILY_MEMBER, PLUGIN]
    sessions = session_factory(engine)
    fill_study(sessions, study, participants=4, population="stubborn")  # 12 learned episodes
    with sessions() as s:
        v0 = s.get(ModelVersion, (study.id, 0))
        assert v0 is not None
        assert (v0.features, v0.memory, v0.theta) == (names, 2, [0.0] * len(names))
    db = Database(db_url)
    try:
        run = Trainer(db, study).tick()
    finally:
        db.dispose()
    assert run is not None
    assert run.status == "accepted", run.reason
    assert run.model_version is not None
    assert run.model_version >= 1
    with sessions() as s:
        versions = list(s.scalars(sa.select(ModelVersion).where(ModelVersion.study_id == study.id)))
        assert len(versions) >= 2  # 0, the prior refit, the learned fit
        for mv in versions:  # every version the trainer wrote records the study's features
            assert mv.features == names, mv.version
            assert len(mv.theta) == len(names)
        mv = s.get(ModelVersion, (study.id, run.model_version))
        assert mv is not None
        assert mv.kind == "learned"
        theta = dict(zip(mv.features, mv.theta, strict=True))
        assert theta[PLUGIN] != 0.0  # fitted: stubborn users rotate back after a rotation
        assert all(np.isfinite(list(theta.values())))
        # the model the server serves the learned condition is that version, with it
        assert model_version_for(Repository(s), study.id, "learned") == mv.version
        model = EngineCache(study).model("open", mv)
    assert model.features.names == tuple(names)
    assert model.theta.tolist() == mv.theta
    # ...and it evaluates the plug-in: 1 for ROTATE right after a ROTATE, 0 otherwise
    col = names.index(PLUGIN)
    after_rotate = push_context(0, encode_step(ROTATE, ROTATED, KEEP), 2)
    after_left = push_context(0, encode_step(LEFT, MOVED, KEEP), 2)
    bound = model.bound_features
    s0 = model.world.start_state
    assert bound.compute(s0, after_rotate, False)[:, :, col].tolist() == [[0, 0, 0, 0, 1]] * (
        model.world.n_goals
    )
    assert not bound.compute(s0, after_left, False)[:, :, col].any()


def test_a_changed_features_list_keeps_version_0_s_and_says_so(
    tmp_path: Path, engine: sa.Engine, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    first = load_study(path)
    sessions = session_factory(engine)
    with sessions.begin() as s:
        ensure_study(s, first)
    path.write_text(STUDY.replace(f', "{PLUGIN}"', ""))
    changed = load_study(path)
    with caplog.at_level(logging.WARNING, logger="server.study.service"), sessions.begin() as s:
        ensure_study(s, changed)
        v0 = s.get(ModelVersion, (first.id, 0))
        assert v0 is not None
        assert v0.features == list(first.feature_set().names)  # not the file's new list
    assert "differ from model version 0's" in caplog.text
    assert PLUGIN in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="server.study.service"), sessions.begin() as s:
        ensure_study(s, first)  # the same features: nothing to say
    assert caplog.text == ""
