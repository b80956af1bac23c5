"""The prior p_me refit on the study's own direct-teleoperation data (practice rounds and
direct trials), played through the same path as the websocket (server/study/play.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.orm import Session

from server.cli import main
from server.db import head_revision, make_engine, session_factory, upgrade
from server.engine import make_user
from server.study.config import StudyConfig, demo_study
from server.study.models.study import Episode, Participant
from server.study.models.training import ModelVersion
from server.study.play import EngineCache, model_version_for, next_episode
from server.study.prior import demonstrations, fit_prior
from server.study.repository import Repository
from server.study.service import advance, allocate, ensure_study
from tests.helpers.play import finish, play_key

SECRET = "training-" + "x" * 32


@pytest.fixture
def study() -> StudyConfig:
    return demo_study().model_copy(
        update={
            "id": "training-test",
            "maps": ["swamps"],
            "conditions": ["prior", "learned"],
            "practice_trials": 5,
            "trials_per_participant": 1,
        }
    )


def _participant(
    session: Session, study: StudyConfig, worker: str, platform: str = "mturk"
) -> Participant:
    alloc = allocate(
        session,
        study,
        platform=platform,
        worker_id=worker,
        assignment_id=f"A-{worker}",
        hit_id="H",
        external_session_id=None,
        secret=SECRET,
    )
    advance(session, alloc.participant, "consented")
    advance(session, alloc.participant, "started")
    session.commit()
    return alloc.participant


def _play_practice(
    session: Session, study: StudyConfig, cache: EngineCache, participant: Participant, seed: int
) -> int:
    """Play the participant's practice rounds to the end as a beta = 3 Boltzmann user;
    the number of keys pressed."""
    rng = np.random.default_rng(seed)
    user = make_user("boltzmann", beta=3.0)
    repo = Repository(session)
    keys = 0
    while True:
        episode = next_episode(session, study, participant, cache)
        assert episode is not None
        if not episode.practice:
            session.commit()
            return keys
        mv = repo.get_model_version(study.id, episode.model_version or 0)
        assert mv is not None
        live = cache.live(episode, mv)
        user.begin_trial(live.world, episode.goal)
        while not live.done:
            key = user.act(live.observation(), rng)
            played = play_key(session, episode, live, seq=live.t, key=key, client_ms=None)
            keys += 1
        finish(session, episode, reached=played.record.reached)
        session.commit()


def test_practice_rounds_refit_the_prior_and_new_episodes_use_it(
    session: Session, study: StudyConfig
) -> None:
    cache = EngineCache(study)
    workers = [_participant(session, study, f"W{i}") for i in range(16)]
    pressed = sum(_play_practice(session, study, cache, p, seed=i) for i, p in enumerate(workers))
    # A bot's practice is rehearsal, not data; a running episode is not over yet.
    bot = _participant(session, study, "BOT1", platform="bot")
    _play_practice(session, study, cache, bot, seed=99)
    first_scored = next_episode(session, study, workers[0], cache)
    assert first_scored is not None
    assert (first_scored.model_version, first_scored.practice) == (0, False)
    session.commit()

    data = demonstrations(session, study)
    assert (data.episodes, data.n_steps) == (16 * 5, pressed)
    fit = fit_prior(session, study)
    session.commit()
    assert fit.version is not None
    assert (fit.version.version, fit.version.kind) == (1, "prior")
    assert fit.n_steps == pressed > 1200
    assert fit.beta == pytest.approx(3.0, rel=0.2)
    assert fit.version.prior["beta"] == fit.beta
    assert fit.version.theta == [0.0] * len(fit.version.features)
    assert fit.nll is not None

    # New episodes of every condition use the refit prior (no learned version yet);
    # the episode that was already running keeps version 0.
    repo = Repository(session)
    assert model_version_for(repo, study.id, "prior") == 1
    assert model_version_for(repo, study.id, "learned") == 1
    late = _participant(session, study, "W-late")
    episode = next_episode(session, study, late, cache)
    assert episode is not None
    assert episode.model_version == 1
    running = session.get(Episode, first_scored.id)
    assert running is not None
    assert running.model_version == 0
    with_bots = demonstrations(session, study, include_bots=True)
    assert with_bots.episodes == 16 * 5 + 5


def test_a_learned_version_is_used_by_learned_trials_only(
    session: Session, study: StudyConfig
) -> None:
    repo = Repository(session)
    repo.lock_study(study.id)
    base = repo.get_model_version(study.id, 0)
    assert base is not None
    learned = repo.add_model_version(
        ModelVersion(
            study_id=study.id,
            kind="learned",
            features=list(base.features),
            memory=base.memory,
            theta=[0.1] * len(base.features),
            lambda_=0.01,
            prior=dict(base.prior),
            n_steps=10,
        )
    )
    session.commit()
    assert learned.version == 1
    assert model_version_for(repo, study.id, "learned") == 1
    assert model_version_for(repo, study.id, "prior") == 0
    assert model_version_for(repo, study.id, "timeopt") == 0


def test_without_enough_data_nothing_is_stored(session: Session, study: StudyConfig) -> None:
    fit = fit_prior(session, study)
    assert fit.version is None
    assert (fit.n_steps, fit.beta, fit.nll) == (0, 1.0, None)
    assert [mv.version for mv in Repository(session).list_model_versions(study.id)] == [0]
    with pytest.raises(ValueError, match="min_steps"):
        fit_prior(session, study, min_steps=0)


def test_episodes_on_a_changed_map_are_left_out(session: Session, study: StudyConfig) -> None:
    cache = EngineCache(study)
    worker = _participant(session, study, "W1")
    _play_practice(session, study, cache, worker, seed=1)
    session.execute(sa.update(Episode).values(map_digest="0" * 64))
    session.commit()
    data = demonstrations(session, study)
    assert (data.episodes, data.n_steps, data.skipped_changed_map) == (0, 0, 5)


def test_the_models_command_lists_and_refits(
    tmp_path: Path, study: StudyConfig, capsys: pytest.CaptureFixture[str]
) -> None:
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    (tmp_path / "study.toml").write_text(study.to_toml())
    argv = ["--database-url", url, "--study", str(tmp_path / "study.toml")]
    with pytest.raises(SystemExit) as exc:  # no such file yet
        main(["models", "list", "--database-url", url])
    assert exc.value.code == 2
    assert "no database file" in capsys.readouterr().err
    upgrade(url, "0001")
    with pytest.raises(SystemExit):  # an older schema
        main(["models", "list", *argv])
    assert f"is at revision 0001, this version needs {head_revision()}" in capsys.readouterr().err
    upgrade(url)
    with pytest.raises(SystemExit):  # the server never ran this study
        main(["models", "list", *argv])
    assert "start `assistlab serve` with it once" in capsys.readouterr().err
    engine = make_engine(url)
    try:
        with session_factory(engine)() as session:
            ensure_study(session, study)
            cache = EngineCache(study)
            for i in range(4):
                _play_practice(session, study, cache, _participant(session, study, f"C{i}"), i)
            _play_practice(session, study, cache, _participant(session, study, "B", "bot"), 9)
    finally:
        engine.dispose()

    assert main(["models", "fit-prior", "--min-steps", "100000", *argv]) == 0
    refused = json.loads(capsys.readouterr().out)
    assert refused["stored"] is False
    assert "fewer than --min-steps 100000" in refused["reason"]
    assert main(["models", "fit-prior", *argv]) == 0
    fitted = json.loads(capsys.readouterr().out)
    assert (fitted["stored"], fitted["version"], fitted["n_episodes"]) == (True, 1, 20)
    assert main(["models", "fit-prior", "--include-bots", *argv]) == 0
    assert json.loads(capsys.readouterr().out)["n_episodes"] == 25
    assert main(["models", "list", *argv]) == 0
    versions = json.loads(capsys.readouterr().out)["versions"]
    assert [(v["version"], v["kind"]) for v in versions] == [
        (0, "prior"),
        (1, "prior"),
        (2, "prior"),
    ]
    assert versions[1]["prior"]["beta"] == fitted["beta"]
    assert versions[1]["n_steps"] == fitted["n_steps"]


def test_the_study_files_exploration_reaches_learned_episodes_and_replays(
    session: Session, study: StudyConfig
) -> None:
    """``[training] explore_budget`` gives the learned condition's episodes an explorer,
    seeded by the episode's id: a replay of the same keys makes the same switches."""
    explore = study.training.model_copy(update={"explore_budget": 6.0, "explore_rate": 1.0})
    cfg = study.model_copy(
        update={"training": explore, "practice_trials": 0, "conditions": ["learned"]}
    )
    cache = EngineCache(cfg)
    participant = _participant(session, cfg, "W-explore")
    episode = next_episode(session, cfg, participant, cache)
    assert episode is not None
    assert episode.condition == "learned"
    mv = Repository(session).get_model_version(cfg.id, episode.model_version or 0)
    assert mv is not None
    live = cache.live(episode, mv)
    assert live.explorer is not None
    assert live.explorer.left == 6.0
    user = make_user("stubborn", rho=1.0)
    user.begin_trial(live.world, episode.goal)
    rng = np.random.default_rng(0)
    keys, actions = [], []
    while not live.done and live.t < 60:
        keys.append(int(user.act(live.observation(), rng)))
        actions.append(live.step(keys[-1]).action)
    again = cache.live(episode, mv)
    assert again.explorer is not None
    assert again.explorer.seed == live.explorer.seed  # from the episode's id, not a clock
    assert [again.step(k).action for k in keys] == actions
    # the prior model switches where timeopt does, so exploring needs a learned KEEP:
    # the explorer was consulted and stayed within its budget
    assert live.explorer.left >= 0.0
    assert live.explorer.explored * live.explorer.price <= 6.0
    prior_cfg = cfg.model_copy(update={"conditions": ["prior"]})
    other = _participant(session, prior_cfg, "W-prior")
    prior_episode = next_episode(session, prior_cfg, other, EngineCache(prior_cfg))
    assert prior_episode is not None
    assert EngineCache(prior_cfg).live(prior_episode, mv).explorer is None
