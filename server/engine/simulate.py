"""The offline DAgger experiment with a population of simulated users.

Pure: returns a JSON-ready dict; the CLI prints, writes and plots it. Every condition
plays the same participants with the same random streams (common random numbers), so
differences between conditions are the assistance's, not the dice's. Same seed, same
numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import stats as sps

from .assist import CONDITIONS, Assistant, RuleAwareOracle
from .dagger import Dagger
from .episode import EpisodeLog, run_episode
from .explore import Exploration
from .featureset import FeatureSet
from .maps import GridMap, load_map
from .oracle import ResponseOracle
from .populations import has_rule
from .predictor import MaxEntPrior, UserModel
from .screen import TYPED_AHEAD, UnseenRate
from .timing import TimingModel, run_timed_episode, unseen_keys
from .users import resolve_population
from .values import soft_values
from .world import ROTATE, SWITCH, World, WorldConfig

__all__ = ["SimulationConfig", "ci95", "run_simulation", "summarise"]

Progress = Callable[[int, int, str], None]
UNSEEN = ("perceived", "response")


@dataclass(frozen=True)
class SimulationConfig:
    """One experiment. ``episodes`` is per round and per condition; participants play
    ``trials_per_participant`` trials in a row; ``practice_episodes`` direct-teleoperation
    trials (other participants) fit p_me before round 0."""

    population: str = "stubborn"
    user_params: dict[str, float] = field(default_factory=dict)
    map: str = "maze"
    rounds: int = 5
    episodes: int = 40
    trials_per_participant: int = 1
    horizon: int = 2
    heuristic: str = "takeover"
    seed: int = 0
    conditions: tuple[str, ...] = CONDITIONS
    practice_episodes: int = 40
    features: FeatureSet = field(default_factory=FeatureSet)
    world: WorldConfig = field(default_factory=WorldConfig)
    oracle: bool = False
    """Also play ``oracle`` each round: the policy that knows the population's rule, to
    calibrate what knowing it is worth (not a study condition): :class:`RuleAwareOracle`
    with its ``fight_rate(recent)`` where it has one (``owner``), else
    :class:`ResponseOracle` bound to each participant (its ``switch_response``)."""
    timing: TimingModel | None = None
    """Users in time (:mod:`server.engine.timing`): keys pressed on a clock, chosen from
    what was on the screen a reaction time before, over a link. None: idealised users
    who choose every key after seeing the result of the one before."""
    typed_ahead: str = "price"
    """How assistance treats a worker who types ahead (:data:`TYPED_AHEAD`: ``apply``,
    ``hold`` or ``price``, :meth:`LiveEpisode.step`); the study's default. Without
    ``timing`` no key is typed ahead and it changes nothing."""
    unseen: str = "perceived"
    """How the learner reads a key chosen before an automatic switch was in view
    (``timing`` only): ``perceived`` (as chosen in the state the user saw) or
    ``response`` (as the user's answer to the switch, the idealised learner's reading)."""
    explore: float = 0.0
    """Exploration with a price in the ``learned`` condition (``explore.py``): the most
    an episode may be charged for exploratory switches, in cost units (each is charged
    ``c_sw + c(ROTATE)``, 3 by default); 0 is off."""
    explore_rate: float = 0.5
    """The probability of exploring at each opportunity while the budget lasts."""

    def __post_init__(self) -> None:
        for n in ("rounds", "episodes", "trials_per_participant"):
            if getattr(self, n) < 1:
                raise ValueError(f"{n} must be >= 1, got {getattr(self, n)}")
        if self.practice_episodes < 0:
            raise ValueError(f"practice_episodes must be >= 0, got {self.practice_episodes}")
        if not 0 <= self.horizon <= 3:
            raise ValueError(f"horizon must be 0..3, got {self.horizon}")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad or not self.conditions:
            raise ValueError(f"unknown conditions {bad}; valid: {', '.join(CONDITIONS)}")
        if self.typed_ahead not in TYPED_AHEAD:
            raise ValueError(
                f"typed_ahead must be one of {', '.join(TYPED_AHEAD)}, got {self.typed_ahead!r}"
            )
        if self.unseen not in UNSEEN:
            raise ValueError(f"unseen must be one of {', '.join(UNSEEN)}, got {self.unseen!r}")
        Exploration(self.explore, self.explore_rate)  # validates both
        if self.explore and self.timing is not None:
            raise ValueError("exploration is not available with a timing model yet")
        if self.timing is not None and self.timing.page.predict and self.typed_ahead == "hold":
            raise ValueError("typed_ahead 'hold' does not run with a predicting page")
        cls = resolve_population(self.population)
        if self.oracle and not has_rule(cls):
            raise ValueError(
                f"population {self.population!r} has no switch rule (a switch_response(s) "
                f"method, docs/users.md), so there is no rule-aware oracle for it"
            )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        d["features"] = {
            "names": list(self.features.names),
            "memory": self.features.memory,
            "confidence": self.features.confidence,
        }
        if self.timing is None:
            # the idealised users' config stays what it always was
            for key in ("timing", "typed_ahead", "unseen"):
                d.pop(key)
        if not self.explore:
            for key in ("explore", "explore_rate"):  # off: the config it always was
                d.pop(key)
        return d


def ci95(x: np.ndarray) -> list[float]:
    """``[low, high]``: the 95% t interval of the mean of ``x`` (``[m, m]`` for fewer than
    two values or no spread)."""
    m = float(np.mean(x))
    if x.size < 2 or float(np.std(x)) == 0.0:
        return [m, m]
    half = float(sps.t.ppf(0.975, x.size - 1) * np.std(x, ddof=1) / math.sqrt(x.size))
    return [m - half, m + half]


def summarise(episodes: list[EpisodeLog]) -> dict[str, Any]:
    """Per-round figures of one condition."""
    st = [e.stats() for e in episodes]
    cost = np.array([s.user_cost for s in st])
    rot_time = sum(float(e.time[e.inputs == ROTATE].sum()) for e in episodes)
    total_time = sum(s.time for s in st)
    return {
        "episodes": len(st),
        "user_cost_mean": float(cost.mean()),
        "user_cost_ci95": ci95(cost),
        "inputs_mean": float(np.mean([s.inputs for s in st])),
        "time_mean": float(np.mean([s.time for s in st])),
        "fights_mean": float(np.mean([s.fights for s in st])),
        "rotations_mean": float(np.mean([s.rotations for s in st])),
        "switches_mean": float(np.mean([s.switches for s in st])),
        "rotation_time_share": rot_time / total_time if total_time else 0.0,
        "success_rate": float(np.mean([s.reached for s in st])),
        **_timing_summary(episodes),
        **_explore_summary(episodes),
    }


def _explore_summary(episodes: list[EpisodeLog]) -> dict[str, Any]:
    """Exploratory switches per episode, for a condition that explored."""
    if not any("explored" in e.extra for e in episodes):
        return {}
    return {"explored_mean": float(np.mean([e.extra.get("explored", 0.0) for e in episodes]))}


def _timing_summary(episodes: list[EpisodeLog]) -> dict[str, Any]:
    """What the worker saw, for timed records: the share of keys pressed before the step
    before had finished drawing, the median interval between presses, and the share of
    automatic switches whose next key was chosen before the switch was in view."""
    timed = [e for e in episodes if e.timed and e.n_steps]
    if not timed:
        return {}
    ahead = np.concatenate([np.asarray(e.seen) < np.arange(e.n_steps) - 1 for e in timed])
    gaps = np.concatenate([np.diff(np.asarray(e.press_ms)) for e in timed])
    sw = unseen_sw = 0
    for e in timed:
        reaction = float(e.extra.get("reaction_ms", 0.0))
        after = np.flatnonzero(e.actions[:-1] == SWITCH) + 1
        sw += after.size
        unseen_sw += int(unseen_keys(e, reaction)[after].sum())
    return {
        "typed_ahead_share": float(ahead.mean()),
        "press_interval_median_ms": float(np.median(gaps)) if gaps.size else None,
        "switches_unseen_share": unseen_sw / sw if sw else None,
    }


def _seed(seed: int, *path: int) -> int:
    """One 64-bit integer from (seed, path): an episode's exploration seed."""
    return int(np.random.SeedSequence([seed, *path]).generate_state(1, np.uint64)[0])


def _rng(seed: int, *path: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *path]))


def _play(
    world: World,
    cfg: SimulationConfig,
    assistant: Assistant | RuleAwareOracle | ResponseOracle,
    predictor: UserModel,
    stream: int,
    round_: int,
    n_episodes: int,
    first_id: int,
) -> list[EpisodeLog]:
    """Participants play their trials in a row. Streams depend on (seed, stream, round,
    participant) only, never on the condition."""
    cls = resolve_population(cfg.population)
    tpp = cfg.trials_per_participant
    logs: list[EpisodeLog] = []
    for p in range(math.ceil(n_episodes / tpp)):
        user = cls(**cfg.user_params)
        if isinstance(assistant, ResponseOracle):
            assistant.bind_user(user)
        rate = UnseenRate()
        goals_rng = _rng(cfg.seed, stream, round_, p, 0)
        act_rng = _rng(cfg.seed, stream, round_, p, 1)
        for trial in range(min(tpp, n_episodes - p * tpp)):
            goal = int(goals_rng.integers(world.n_goals))
            if cfg.timing is None:
                explore = None
                if cfg.explore and assistant.condition == "learned":
                    explore = Exploration(cfg.explore, cfg.explore_rate)
                log = run_episode(
                    world,
                    user,
                    goal,
                    assistant,
                    predictor,
                    act_rng,
                    explore=explore,
                    explore_seed=_seed(cfg.seed, stream, round_, p, trial),
                )
            else:
                log = run_timed_episode(
                    world,
                    user,
                    goal,
                    assistant,
                    predictor,
                    act_rng,
                    cfg.timing,
                    typed_ahead=cfg.typed_ahead,
                    unseen_rate=rate,
                )
                log.extra["reaction_ms"] = cfg.timing.reaction_ms
            log.episode_id = first_id + len(logs)
            # unique per condition across rounds: the learner holds out by participant
            log.participant, log.trial = round_ * 1_000_000 + p, trial
            logs.append(log)
    return logs


def run_simulation(cfg: SimulationConfig, progress: Progress | None = None) -> dict[str, Any]:
    grid: GridMap = load_map(cfg.map)
    world = World(grid, cfg.world)
    cls = resolve_population(cfg.population)
    n_cond = len(cfg.conditions) + (1 if cfg.oracle else 0)
    total = cfg.rounds * n_cond + (1 if cfg.practice_episodes else 0)
    done = 0

    def tick(label: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total, label)

    # Practice in direct teleoperation fits p_me (its beta and time weight).
    fitter = MaxEntPrior()
    default_model = UserModel(world, soft_values(world), features=cfg.features)
    if cfg.practice_episodes:
        practice = _play(
            world, cfg, Assistant(world, "direct"), default_model, 1, 0, cfg.practice_episodes, 0
        )
        fitter.fit(
            world,
            np.concatenate([e.states for e in practice]),
            np.concatenate([e.inputs for e in practice]),
            np.concatenate([np.full(e.n_steps, e.goal) for e in practice]),
        )
        tick("practice")
    else:
        fitter.fit(world, [], [], [])
    prior_model = UserModel(world, fitter.values_, features=cfg.features)
    reaction = (
        cfg.timing.reaction_ms if cfg.timing is not None and cfg.unseen == "perceived" else None
    )
    dagger = Dagger(prior_model, reaction_ms=reaction)
    conditions = (*cfg.conditions, *(("oracle",) if cfg.oracle else ()))
    results: dict[str, list[dict[str, Any]]] = {c: [] for c in conditions}
    next_id = 1_000_000
    for r in range(cfg.rounds):
        played: dict[str, list[EpisodeLog]] = {}
        for cond in conditions:
            model = dagger.model if cond == "learned" else prior_model
            assistant: Assistant | RuleAwareOracle | ResponseOracle
            if cond == "oracle" and callable(getattr(cls, "fight_rate", None)):
                rule = cls(**cfg.user_params).fight_rate  # type: ignore[attr-defined]
                assistant = RuleAwareOracle(world, rule, memory=cfg.features.memory)
            elif cond == "oracle":
                assistant = ResponseOracle(world)
            else:
                assistant = Assistant(
                    world, cond, model=model, horizon=cfg.horizon, heuristic=cfg.heuristic
                )
            logs = _play(world, cfg, assistant, model, 2, r, cfg.episodes, next_id)
            next_id += len(logs)
            row: dict[str, Any] = {"round": r, **summarise(logs), "model_version": model.version}
            if cond == "learned":
                row["heldout_nll"] = dagger.heldout_nll(logs)
                row["heldout_nll_prior"] = Dagger(prior_model, reaction_ms=reaction).heldout_nll(
                    logs
                )
                dagger.add(logs)
                fit_model = dagger.refit()
                fit = dagger.history[-1]
                row["fit"] = {
                    "version": fit_model.version,
                    "lambda": fit.lam,
                    "train_nll": fit.train_nll,
                    "steps": fit.n_steps,
                    "rows": fit.n_rows,
                    "theta": dict(zip(cfg.features.names, fit.theta, strict=True)),
                }
            results[cond].append(row)
            played[cond] = logs
            tick(f"round {r} {cond}")
        if "direct" in played:
            base = np.array([e.stats().user_cost for e in played["direct"]])
            for cond, logs in played.items():
                diff = np.array([e.stats().user_cost for e in logs]) - base
                results[cond][-1]["paired_vs_direct"] = {
                    "mean": float(diff.mean()),
                    "ci95": ci95(diff),
                }
    out: dict[str, Any] = {
        "meta": {
            "config": cfg.to_dict(),
            "map": {
                "name": grid.name,
                "width": grid.width,
                "height": grid.height,
                "goals": grid.n_goals,
                "digest": grid.digest(),
            },
            "prior": {
                "beta": fitter.beta_,
                "w_time": fitter.w_time_,
                "w_input": fitter.w_input_,
                "practice_steps": fitter.n_steps_,
                "nll": fitter.nll_ if math.isfinite(fitter.nll_) else None,
            },
        },
    }
    out.update(results)
    return out
