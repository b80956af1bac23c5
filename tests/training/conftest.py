"""Fixtures of the trainer's tests: a learned-condition study on the small ``open`` map,
and databases on both backends (the ``db_url`` / ``engine`` fixtures of tests/study)."""

from __future__ import annotations

import pytest

from server.study.config import StudyConfig, Training, demo_study
from tests.study.conftest import db_url, engine  # noqa: F401  (fixtures)

__all__ = ["loop_study"]


def loop_study(**training: object) -> StudyConfig:
    """One map, the learned condition only, a practice round and three trials each."""
    return demo_study().model_copy(
        update={
            "id": "loop-test",
            "maps": ["open"],
            "conditions": ["learned"],
            "practice_trials": 1,
            "trials_per_participant": 3,
            "training": Training(
                **{"every_episodes": 10, "min_steps": 100, "include_bots": True, **training}
            ),
        }
    )


@pytest.fixture
def study() -> StudyConfig:
    return loop_study()
