"""The experiment's claims at a small size with fixed seeds (issue: "Must show").

Each condition plays the same participants with the same random streams, so these
comparisons are paired; docs/results.md has the full-size runs.
"""

from __future__ import annotations

from typing import Any

import pytest

from server.engine.simulate import SimulationConfig, run_simulation

ROUNDS, EPISODES = 3, 20


def _last(result: dict[str, Any], cond: str) -> float:
    return float(result[cond][-1]["user_cost_mean"])


@pytest.fixture(scope="module")
def stubborn() -> dict[str, Any]:
    return run_simulation(
        SimulationConfig(
            population="stubborn",
            user_params={"rho": 0.8},
            map="maze",
            rounds=ROUNDS,
            episodes=EPISODES,
            seed=0,
        )
    )


@pytest.fixture(scope="module")
def boltzmann() -> dict[str, Any]:
    return run_simulation(
        SimulationConfig(
            population="boltzmann",
            map="maze",
            rounds=ROUNDS,
            episodes=EPISODES,
            seed=0,
        )
    )


@pytest.fixture(scope="module")
def contextual() -> dict[str, Any]:
    return run_simulation(
        SimulationConfig(
            population="contextual",
            map="swamps",
            rounds=ROUNDS,
            episodes=EPISODES,
            seed=0,
        )
    )


def test_stubborn_learned_beats_timeopt_and_matches_direct(stubborn: dict[str, Any]) -> None:
    learned, timeopt, direct = (_last(stubborn, c) for c in ("learned", "timeopt", "direct"))
    assert learned < 0.9 * timeopt
    assert learned <= 1.02 * direct
    # it got there by learning to stop provoking fights, not by luck
    assert stubborn["learned"][0]["fights_mean"] > 5
    assert stubborn["learned"][-1]["fights_mean"] < 0.5 * stubborn["learned"][0]["fights_mean"]


def test_stubborn_fights_surprise_the_prior_not_the_learned_model(
    stubborn: dict[str, Any],
) -> None:
    nll = [r["heldout_nll"] for r in stubborn["learned"]]
    prior_nll = [r["heldout_nll_prior"] for r in stubborn["learned"]]
    assert nll[0] == pytest.approx(prior_nll[0])  # round 0 runs p_0 = p_me
    # p_me finds the fights of round 0 very unlikely; once the model knows this user,
    # the data its policy collects are predicted well
    assert nll[0] > 3 * max(nll[1:])
    theta = stubborn["learned"][-1]["fit"]["theta"]
    assert theta["fight"] + theta["fight_x_good_mode"] > 1.0  # undoing a switch is likely


def test_learned_rounds_are_tagged_with_the_model_that_chose_them(
    stubborn: dict[str, Any],
) -> None:
    assert [r["model_version"] for r in stubborn["learned"]] == list(range(ROUNDS))
    assert {r["model_version"] for c in ("direct", "timeopt", "prior") for r in stubborn[c]} == {0}
    # DAgger aggregates: each refit sees every round so far
    steps = [r["fit"]["steps"] for r in stubborn["learned"]]
    assert steps == sorted(steps)
    assert steps[0] < steps[-1]


def test_boltzmann_learned_stays_within_3_percent_of_prior(boltzmann: dict[str, Any]) -> None:
    for learned, prior in zip(boltzmann["learned"], boltzmann["prior"], strict=True):
        assert (
            abs(learned["user_cost_mean"] - prior["user_cost_mean"])
            <= 0.03 * (prior["user_cost_mean"])
        )
    # the prior is right about these users: assistance helps them
    assert _last(boltzmann, "prior") < _last(boltzmann, "direct")


def test_contextual_learned_beats_direct_and_timeopt(contextual: dict[str, Any]) -> None:
    learned = _last(contextual, "learned")
    assert learned < _last(contextual, "direct")
    assert learned < _last(contextual, "timeopt")
    # it still switches (where the user accepts it), unlike direct
    assert contextual["learned"][-1]["switches_mean"] > 1.0
    theta = contextual["learned"][-1]["fit"]["theta"]
    assert theta["fight_x_slow"] > 1.0  # it learned where the user fights


def test_same_seed_same_numbers() -> None:
    cfg = SimulationConfig(
        population="adaptive", map="open", rounds=2, episodes=6, trials_per_participant=3, seed=7
    )
    assert run_simulation(cfg) == run_simulation(cfg)
    other = run_simulation(
        SimulationConfig(
            population="adaptive",
            map="open",
            rounds=2,
            episodes=6,
            trials_per_participant=3,
            seed=8,
        )
    )
    assert other != run_simulation(cfg)


@pytest.fixture(scope="module")
def owner() -> dict[str, Any]:
    """The issue-12 population: its fights depend on its inputs 2 and 3 steps back; the
    rule-aware oracle plays beside the conditions, with no option beyond the defaults."""
    return run_simulation(
        SimulationConfig(
            population="owner", map="maze", rounds=ROUNDS, episodes=EPISODES, oracle=True
        )
    )


def test_owner_learned_takes_most_of_the_oracle_s_gain_with_the_defaults(
    owner: dict[str, Any],
) -> None:
    base = min(_last(owner, "direct"), _last(owner, "timeopt"))
    gain = base - _last(owner, "oracle")
    assert gain > 0  # knowing the rule is worth something here
    assert base - _last(owner, "learned") >= 0.5 * gain
    paired = owner["learned"][-1]["paired_vs_direct"]["ci95"]
    assert paired[1] < 0  # learned beats direct on the same participants and dice
    # it did not learn "never switch": it switches where the owner accepts it
    learned, timeopt = owner["learned"][-1], owner["timeopt"][-1]
    assert learned["switches_mean"] > 3.0
    assert learned["fights_mean"] / learned["switches_mean"] < 0.2
    assert timeopt["fights_mean"] / timeopt["switches_mean"] > 0.5


def test_the_oracle_needs_a_population_with_a_rule() -> None:
    with pytest.raises(ValueError, match="no switch rule"):
        SimulationConfig(population="boltzmann", oracle=True)
    SimulationConfig(population="stubborn", oracle=True)  # stubborn has one
