"""``assistlab simulate``: the offline DAgger experiment with simulated users on a map
(docs/results.md, docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from server.commands.options import (
    Parser,
    ProgressBar,
    add_timing_options,
    check_output,
    integer,
    positive,
    timing_from,
)
from server.engine.assist import CONDITIONS, HEURISTICS
from server.engine.families import expand_features, parse_feature_list
from server.engine.features import DEFAULT_MEMORY
from server.engine.featureset import FeatureSet
from server.engine.maps import MapError, bundled_maps, load_map
from server.engine.populations import has_rule
from server.engine.users import POPULATIONS, Observation, resolve_population
from server.engine.world import INPUT_NAMES, World, WorldConfig

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> Parser:
    p: Parser = sub.add_parser(
        "simulate",
        help="run the offline DAgger experiment with simulated users",
        description="Run the DAgger experiment offline with a population of simulated "
        "users on a map and print a results table (docs/results.md).",
    )
    p.add_argument(
        "--population",
        default="stubborn",
        help=f"simulated users: {', '.join(POPULATIONS)}, or module:Class (default: %(default)s)",
    )
    p.add_argument(
        "--user-param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a keyword argument for the user class, e.g. rho=0.5 (repeatable)",
    )
    p.add_argument(
        "--map",
        default="maze",
        help=f"a bundled map ({', '.join(bundled_maps())}) or a path to a map "
        "file (default: %(default)s)",
    )
    p.add_argument(
        "--rounds",
        type=positive("--rounds"),
        default=5,
        help="DAgger rounds (default: %(default)s)",
    )
    p.add_argument(
        "--episodes",
        type=positive("--episodes"),
        default=40,
        help="episodes per round and condition (default: %(default)s)",
    )
    p.add_argument(
        "--trials-per-participant",
        type=positive("--trials-per-participant"),
        default=1,
        help="trials each simulated participant plays in a row, "
        "carrying its experience (default: %(default)s)",
    )
    p.add_argument(
        "--practice-episodes",
        type=integer("--practice-episodes", 0),
        default=None,
        metavar="N",
        help="direct-teleoperation episodes that fit p_me before round 0 "
        "(default: as many as --episodes)",
    )
    p.add_argument(
        "--horizon",
        type=int,
        choices=range(0, 4),
        default=2,
        metavar="H",
        help="QMDP rollout horizon, 0..3 (default: %(default)s)",
    )
    p.add_argument(
        "--heuristic",
        choices=HEURISTICS,
        default="takeover",
        help="cost-to-go after the rollout (default: %(default)s)",
    )
    p.add_argument(
        "--oracle",
        action="store_true",
        help="also play the rule-aware oracle each round (every bundled population "
        "but boltzmann has a rule; yours with a switch_response(s) method): what "
        "knowing the rule is worth",
    )
    p.add_argument(
        "--memory",
        type=int,
        choices=(1, 2, 3),
        default=DEFAULT_MEMORY,
        metavar="K",
        help="feature memory k in steps, 1..3 (default: %(default)s)",
    )
    p.add_argument(
        "--features",
        default="default",
        metavar="NAME,...",
        help="the learned model's features: names, 'default', families with or without "
        "parameters (fight_x_u[j=2,u=rotate]), module:function, plug-ins; "
        "`assistlab features` lists them (default: %(default)s)",
    )
    p.add_argument(
        "--conditions",
        default=",".join(CONDITIONS),
        help=f"comma-separated subset of {','.join(CONDITIONS)} (default: all)",
    )
    p.add_argument(
        "--seed",
        type=integer("--seed", 0),
        default=0,
        help="random seed, an integer >= 0 (default: %(default)s)",
    )
    p.add_argument(
        "--explore",
        type=_budget,
        default=0.0,
        metavar="BUDGET",
        help="exploration with a price in the learned condition: the most an episode may "
        "be charged for switches the learned policy would not make, in cost units (each "
        "is charged an automatic switch plus a rotation by hand, 3 by default); 0 is off "
        "(default: %(default)s; docs/engine.md)",
    )
    p.add_argument(
        "--explore-rate",
        type=_rate,
        default=0.5,
        metavar="P",
        help="with --explore: the probability of exploring where time-optimal switching "
        "would switch and the learned policy keeps, while the budget lasts (default: "
        "%(default)s)",
    )
    add_timing_options(p)
    p.add_argument(
        "--typed-ahead",
        choices=("apply", "hold", "price"),
        default=None,
        help="how assistance treats a user who types ahead: apply every key as it comes; "
        "hold (no automatic switch after a key with keys waiting behind it); price (hold, "
        "and weigh every switch by the chance that the next key is already chosen); "
        "needs the timing model (default: price, the study's default; apply with "
        "--predict, as a study with planned_steps)",
    )
    p.add_argument(
        "--unseen",
        choices=("perceived", "response"),
        default=None,
        help="the learner reads a key chosen before a switch was in view as chosen in the "
        "state the user saw (perceived) or as its answer to the switch (response, the "
        "idealised reading); timing model only (default: perceived; response with "
        "--predict, as a study with planned_steps)",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON")
    p.add_argument(
        "--plot", type=Path, metavar="PATH", help="write a PNG of user cost per round per condition"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def _budget(v: str) -> float:
    try:
        x = float(v)
    except ValueError:
        x = float("nan")
    if not 0.0 <= x <= 1000.0:
        raise argparse.ArgumentTypeError(f"--explore must be 0..1000 cost units, got {v!r}")
    return x


def _rate(v: str) -> float:
    try:
        x = float(v)
    except ValueError:
        x = float("nan")
    if not 0.0 < x <= 1.0:
        raise argparse.ArgumentTypeError(f"--explore-rate must be in (0, 1], got {v!r}")
    return x


def _parse_params(items: Sequence[str], parser: Parser) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.isidentifier():
            parser.error(f"--user-param must be KEY=VALUE with KEY a name, got {item!r}")
        value: Any
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key] = value
    return out


def dry_run(cls: type, params: dict[str, Any], world: World, parser: Parser, name: str) -> None:
    """Build one user and let it press one key, so that a bad parameter or a broken
    plug-in fails now with one line, not as a traceback in the middle of the run."""
    try:
        user = cls(**params)
        user.begin_trial(world, 0)
        x, y, m = world.coords(world.start_state)
        u = user.act(
            Observation(world.start_state, x, y, m, False, -1, 0), np.random.default_rng(0)
        )
    except Exception as exc:  # a plug-in may raise anything: report it, do not crash
        parser.error(
            f"population {name} with {params or 'no parameters'} failed to play: "
            f"{type(exc).__name__}: {exc}"
        )
    if isinstance(u, bool) or not isinstance(u, int | np.integer) or not 0 <= u <= 4:
        parser.error(
            f"population {name}: act() must return an input 0..4 "
            f"({', '.join(INPUT_NAMES)}), got {u!r}"
        )


def run(args: argparse.Namespace, parser: Parser) -> int:
    from server.engine.simulate import SimulationConfig, run_simulation
    from server.report import format_table, plot_costs

    try:
        cls = resolve_population(args.population)
    except ValueError as exc:
        parser.error(str(exc))
    params = _parse_params(args.user_param, parser)
    try:
        grid = load_map(args.map)
    except MapError as exc:
        parser.error(str(exc))
    dry_run(cls, params, World(grid), parser, args.population)
    conditions = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        parser.error(
            f"unknown condition(s) {', '.join(bad) or '(none)'}; valid: {', '.join(CONDITIONS)}"
        )
    try:
        names = expand_features(parse_feature_list(args.features), args.memory)
        features = FeatureSet(names=names, memory=args.memory)
    except ValueError as exc:
        parser.error(f"--features: {exc}")
    if args.oracle and not has_rule(cls):
        parser.error(
            f"--oracle: population {args.population!r} has no switch rule to give the "
            f"oracle (a switch_response(s) method; docs/users.md)"
        )
    check_output(args.json, "--json", parser)
    check_output(args.plot, "--plot", parser)
    practice = args.episodes if args.practice_episodes is None else args.practice_episodes
    timing = timing_from(args, parser)
    if timing is None and args.typed_ahead is not None:
        parser.error("--typed-ahead needs the timing model: add --rtt-ms (docs/users.md)")
    if args.explore and timing is not None:
        parser.error("--explore does not run with the timing model (--rtt-ms) yet")
    predicting = timing is not None and timing.page.predict
    if timing is not None and timing.page.predict and args.typed_ahead == "hold":
        parser.error(
            "--typed-ahead hold does not run with --predict: hold reads the keys waiting "
            "on the page, and a predicting page sends them as they are pressed; use "
            "price or apply"
        )
    cfg = SimulationConfig(
        population=args.population,
        user_params=params,
        map=args.map,
        rounds=args.rounds,
        episodes=args.episodes,
        trials_per_participant=args.trials_per_participant,
        horizon=args.horizon,
        heuristic=args.heuristic,
        oracle=args.oracle,
        seed=args.seed,
        conditions=conditions,
        practice_episodes=practice,
        features=features,
        world=WorldConfig(),
        timing=timing,
        typed_ahead=args.typed_ahead or ("apply" if predicting else "price"),
        unseen=args.unseen or ("response" if predicting else "perceived"),
        explore=args.explore,
        explore_rate=args.explore_rate,
    )
    progress = None if args.no_progress else ProgressBar()
    result = run_simulation(cfg, progress)
    sys.stdout.write(format_table(result))
    try:
        if args.json is not None:
            text = json.dumps(result, indent=1, sort_keys=True, allow_nan=False)
            args.json.write_text(text + "\n")
            sys.stdout.write(f"wrote {args.json}\n")
        if args.plot is not None:
            plot_costs(result, args.plot)
            sys.stdout.write(f"wrote {args.plot}\n")
    except OSError as exc:  # checked before the run; the disk can still fill up
        parser.error(f"cannot write the results: {exc}")
    return 0
