"""Per-keypress decision latency of the assistance engine.

What is timed is the whole per-keypress work the server does after a user input:
the world step lookup, ``UserModel.log_probs`` for the belief update, ``update_belief``,
``Assistant.decide`` and pushing the step onto the history context. The simulated
user's own choice of key (``user.act``) and the episode record are not timed.

The loop is the one of ``server.engine.episode.run_episode`` with clocks around the
server's part (the script checks once that it takes the same actions).

Phases:
  cold  the first episode of a fresh Assistant and a fresh UserModel (empty rollout
        cache, ``context_info`` cache cleared); the per-map tables (soft values, takeover
        values, bound features) and the model's log-probability tables (``warm()``,
        which ``Assistant`` runs when it is built) are ready beforehand, as when a server
        loads a map and a model: the time of building them is printed separately
  warm  episodes after ``--warmup`` episodes played with the same Assistant and model:
        the caches as they are in a long-running server process

Usage: python benchmarks/bench_decision.py [--quick] [--json PATH]
"""

from __future__ import annotations

import gc
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402  (pins to one core before numpy loads)
import numpy as np  # noqa: E402

from server.engine import (  # noqa: E402
    Assistant,
    FeatureSet,
    SimulationConfig,
    UserModel,
    World,
    context_info,
    encode_step,
    load_map,
    make_user,
    push_context,
    run_episode,
    run_simulation,
    soft_values,
    takeover_values,
    uniform_belief,
    update_belief,
)
from server.engine.users import Observation  # noqa: E402
from server.engine.world import KEEP, SWITCH  # noqa: E402

MAP = "maze"
CONTRACT_US = 1000.0  # p99 <= 1 ms at H = 2 on one core


def fit_learned(world: World, quick: bool, seed: int) -> dict[str, Any]:
    """A realistic nonzero theta: a short DAgger simulation of stubborn users."""
    cfg = SimulationConfig(
        population="stubborn",
        map=MAP,
        rounds=1 if quick else 2,
        episodes=8 if quick else 20,
        practice_episodes=8 if quick else 20,
        conditions=("learned",),
        seed=seed,
    )
    t0 = time.perf_counter()
    res = run_simulation(cfg)
    secs = time.perf_counter() - t0
    fit = res["learned"][-1]["fit"]
    prior = res["meta"]["prior"]
    return {
        "config": {
            k: cfg.to_dict()[k]
            for k in ("population", "rounds", "episodes", "practice_episodes", "seed")
        },
        "seconds": secs,
        "prior": {"beta": prior["beta"], "w_time": prior["w_time"], "w_input": prior["w_input"]},
        "theta": fit["theta"],
        "lambda": fit["lambda"],
        "fit_steps": fit["steps"],
        "fit_rows": fit["rows"],
    }


def timed_episode(
    world: World,
    user: Any,
    goal: int,
    assistant: Assistant,
    predictor: UserModel,
    rng: np.random.Generator,
    out_total: list[int],
    out_belief: list[int],
    out_decide: list[int],
) -> list[int]:
    """run_episode with perf_counter_ns around the server's per-keypress work. Returns
    the actions taken (to check equivalence with run_episode)."""
    clock = time.perf_counter_ns
    limit = world.config.max_steps
    memory = predictor.memory
    threshold = predictor.features.confidence
    nxt, eff_t = world.next_state, world.effect
    goal_at, switched_t, n_goals = world.goal_at, world.switched, world.n_goals
    s, ctx = world.start_state, 0
    belief = uniform_belief(n_goals)
    switched, last_u = False, -1
    actions: list[int] = []
    user.begin_trial(world, goal)
    reached = False
    ruled_out = np.zeros(n_goals, dtype=bool)
    base = int(rng.integers(2**63))  # as run_episode: one generator per input
    for t in range(limit):
        x, y, m = world.coords(s)
        step_rng = np.random.Generator(np.random.PCG64([base, t]))
        u = int(user.act(Observation(s, x, y, m, switched, last_u, t), step_rng))
        t0 = clock()
        s1, e = int(nxt[s, u]), int(eff_t[s, u])
        confident = bool(belief.max() >= threshold)
        loglik = predictor.log_probs(s, ctx, confident)[:, u]
        g_here = int(goal_at[s1])
        reached = g_here == goal
        if g_here >= 0 and not reached:
            ruled_out[g_here] = True
        belief = update_belief(belief, loglik, excluded=ruled_out if ruled_out.any() else None)
        t1 = clock()
        if reached:
            a = KEEP
        else:
            a = assistant.decide(s1, ctx, u, e, belief).action
        if a == SWITCH:
            s1 = int(switched_t[s1])
        ctx = push_context(ctx, encode_step(u, e, a), memory)
        t2 = clock()
        out_total.append(t2 - t0)
        out_belief.append(t1 - t0)
        out_decide.append(t2 - t1)
        actions.append(a)
        s, switched, last_u = s1, a == SWITCH, u
        if reached:
            break
    user.end_trial(reached=reached)
    return actions


def episode_rng(seed: int, ep: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 7, ep]))


def episode_goal(seed: int, ep: int, n_goals: int) -> int:
    return int(np.random.default_rng(np.random.SeedSequence([seed, 8, ep])).integers(n_goals))


def cache_sizes(assistant: Assistant, model: UserModel) -> dict[str, int]:
    return {
        "rollout": len(assistant._cache),
        "log_probs": len(model._tables),
        "context_info": context_info.cache_info().currsize,
    }


def check_equivalence(world: World, make: Any, user_name: str, seed: int) -> bool:
    """The timed loop takes exactly the actions run_episode takes."""
    a1, m1 = make()
    a2, m2 = make()
    for ep in range(2):
        g = episode_goal(seed, ep, world.n_goals)
        log = run_episode(world, make_user(user_name), g, a1, m1, episode_rng(seed, ep))
        acts = timed_episode(
            world, make_user(user_name), g, a2, m2, episode_rng(seed, ep), [], [], []
        )
        if list(log.actions) != acts:
            return False
    return True


def bench_config(
    world: World,
    make: Any,
    user_name: str,
    seed: int,
    warmup: int,
    measure: int,
) -> dict[str, Any]:
    context_info.cache_clear()
    t0 = time.perf_counter()
    assistant, model = make()
    build_ms = (time.perf_counter() - t0) * 1e3
    phases: dict[str, tuple[list[int], list[int], list[int]]] = {
        "cold": ([], [], []),
        "warmup": ([], [], []),
        "warm": ([], [], []),
    }
    sizes: dict[str, dict[str, int]] = {}
    gc.collect()
    n_steps = 0
    for ep in range(warmup + measure):
        phase = "cold" if ep == 0 else ("warmup" if ep < warmup else "warm")
        if ep == warmup:
            sizes["after_warmup"] = cache_sizes(assistant, model)
            gc.collect()
        tot, bel, dec = phases[phase]
        g = episode_goal(seed, ep, world.n_goals)
        acts = timed_episode(
            world, make_user(user_name), g, assistant, model, episode_rng(seed, ep), tot, bel, dec
        )
        n_steps += len(acts)
        if ep == 0:
            sizes["after_cold"] = cache_sizes(assistant, model)
    sizes["end"] = cache_sizes(assistant, model)
    out: dict[str, Any] = {
        "episodes": warmup + measure,
        "steps": n_steps,
        "caches": sizes,
        "model_build_ms": build_ms,
    }
    for name, (tot, bel, dec) in phases.items():
        if name == "warmup":
            continue
        us = 1e-3
        out[name] = {
            "total_us": C.percentiles(np.asarray(tot) * us),
            "belief_us": C.percentiles(np.asarray(bel) * us),
            "decide_us": C.percentiles(np.asarray(dec) * us),
        }
    return out


def main() -> None:
    ap = C.parser(__doc__.splitlines()[0])
    ap.add_argument("--user", default="stubborn", help="simulated user population")
    ap.add_argument("--warmup", type=int, default=None, help="episodes before 'warm'")
    ap.add_argument("--measure", type=int, default=None, help="warm episodes measured")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    info = C.machine_info()
    C.print_machine(info)
    warmup = args.warmup if args.warmup is not None else (3 if args.quick else 100)
    measure = args.measure if args.measure is not None else (2 if args.quick else 50)
    horizons = (1, 2) if args.quick else (1, 2, 3)

    world = World(load_map(MAP))
    print(
        f"map {MAP}: {world.width}x{world.height}, {world.n_states} states, "
        f"{world.n_goals} goals; user {args.user}; warm-up {warmup} episodes, "
        f"warm = the next {measure} episodes"
    )
    fitted = fit_learned(world, args.quick, args.seed)
    pr = fitted["prior"]
    prior = soft_values(world, beta=pr["beta"], w_time=pr["w_time"], w_input=pr["w_input"])
    tk = takeover_values(world)
    features = FeatureSet()
    theta = np.array([fitted["theta"][n] for n in features.names])
    print(
        f"fitted in {fitted['seconds']:.1f} s (stubborn DAgger, {fitted['fit_steps']} steps, "
        f"lambda {fitted['lambda']:g}): prior beta {pr['beta']:.3f}, w_time "
        f"{pr['w_time']:.3f}; theta = "
        + ", ".join(f"{n} {v:+.2f}" for n, v in fitted["theta"].items())
    )

    def maker(condition: str, h: int) -> Any:
        def make() -> tuple[Assistant, UserModel]:
            th = theta if condition == "learned" else None
            model = UserModel(world, prior, features=features, theta=th, takeover=tk)
            _ = model.bound_features  # per-model tables: built at model load
            return Assistant(world, condition, model=model, horizon=h, takeover=tk), model

        return make

    configs = [("timeopt", 0)] + [(c, h) for c in ("prior", "learned") for h in horizons]
    results: list[dict[str, Any]] = []
    ok = check_equivalence(world, maker("learned", 2), args.user, args.seed)
    print(f"timed loop takes the same actions as run_episode: {ok}")
    for cond, h in configs:
        r = bench_config(world, maker(cond, h), args.user, args.seed, warmup, measure)
        r.update({"condition": cond, "horizon": h})
        results.append(r)

    print()
    print("per-keypress latency, microseconds (log_probs + update_belief + decide)")
    rows = []
    for r in results:
        for ph in ("cold", "warm"):
            t, d = r[ph]["total_us"], r[ph]["decide_us"]
            c = r["caches"]["after_cold" if ph == "cold" else "end"]
            rows.append(
                [
                    r["condition"],
                    r["horizon"],
                    ph,
                    t["n"],
                    t["p50"],
                    t["p90"],
                    t["p99"],
                    t["max"],
                    r[ph]["belief_us"]["p50"],
                    d["p50"],
                    c["rollout"],
                    c["log_probs"],
                    round(r["model_build_ms"], 1) if ph == "cold" else "",
                ]
            )
    C.print_table(
        [
            "condition",
            "H",
            "phase",
            "n",
            "p50",
            "p90",
            "p99",
            "max",
            "belief p50",
            "decide p50",
            "rollout cache",
            "log_probs tables",
            "model build ms",
        ],
        rows,
    )
    h2 = next((r for r in results if r["condition"] == "learned" and r["horizon"] == 2), None)
    if h2 is not None:
        p99w, p99c = h2["warm"]["total_us"]["p99"], h2["cold"]["total_us"]["p99"]
        print(
            f"\ncontract p99 <= {CONTRACT_US:.0f} us at H=2 (learned): warm p99 {p99w:.1f} us "
            f"-> {'met' if p99w <= CONTRACT_US else 'NOT met'}; cold p99 {p99c:.1f} us -> "
            f"{'met' if p99c <= CONTRACT_US else 'NOT met'}"
        )
    C.write_json(
        args.json,
        {
            "benchmark": "decision",
            "quick": args.quick,
            "machine": info,
            "map": {"name": MAP, "states": world.n_states, "goals": world.n_goals},
            "user": args.user,
            "warmup_episodes": warmup,
            "measured_episodes": measure,
            "fitted": fitted,
            "equivalent_to_run_episode": ok,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
