"""The live trainer under load: keypress latency while a fit runs, and hot-swap delay.

Part 1, **keypresses during a fit**: a fresh SQLite study database is filled with
``--fit-steps`` stored learned steps (simulated stubborn participants written as the
server stores them, ``server.training.synthetic``), then ``assistlab serve`` (one
process, its embedded trainer fitting in a child process, as by default) serves
``--bots`` human-paced bots (``--think-ms``) in alternating phases, ``--rounds`` of each:
no fit, then fits back to back (a manual request is queued whenever none is waiting or
running). Printed per phase and, per kind, the median over its phases: the keypress
round trip (bot's send to its ``step`` frame) p50 / p90 / p99 / max, and the share of a
loaded phase a fit was running.

Part 2, **hot-swap delay** for each of ``--sizes`` stored learned steps: a fresh
database of that size, ``assistlab serve`` with ``ASSISTLAB_TRAINER=off`` and bots
playing throughout, and one fit by a trainer in this process. Printed: the fit's read
and fit seconds, and the delay from the new version's commit (``activated_at``) to the
first episode that recorded it, and to ``/healthz`` reporting it.

On Linux this process (bots) is pinned to core 0 and the server to core 1; the fit's
child process inherits the server's core, as it would on a one-core deployment.
``--no-pin`` pins nothing.

Usage: python benchmarks/bench_trainer.py [--quick] [--json PATH] [--no-pin]
       [--fit-steps N] [--sizes N,N,...] [--bots N] [--think-ms MS]
"""

from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as C  # noqa: E402  (pins to one core before numpy loads)
import httpx2  # noqa: E402
import sqlalchemy as sa  # noqa: E402

from server.bots import run_bots, run_bots_async  # noqa: E402
from server.bots.local import local_server  # noqa: E402
from server.db import Database, make_engine, session_factory, upgrade  # noqa: E402
from server.study.config import load_study  # noqa: E402
from server.study.models.study import Episode
from server.study.models.training import ModelVersion, TrainerRun  # noqa: E402
from server.training.runs import request_fit  # noqa: E402
from server.training.synthetic import fill_study  # noqa: E402
from server.training.trainer import Trainer  # noqa: E402

STUDY = """
id = "bench-trainer"
name = "trainer benchmark"
maps = ["open"]
conditions = ["learned"]
trials_per_participant = 3
practice_trials = 1

[training]
every_episodes = 1000000000  # only the benchmark's own requests start a fit
min_steps = 1
include_bots = true
"""
STEPS_PER_PARTICIPANT = 54  # about, on `open` with stubborn users (3 trials + practice)


@contextmanager
def serve(tmp: Path, url: str, *, pin: bool, **settings: str) -> Iterator[str]:
    cores = os.cpu_count() or 1

    def pin_server() -> None:
        if pin and cores > 1 and hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {1})
        elif hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, set(range(cores)))

    env = {"ASSISTLAB_MIN_KEY_INTERVAL_MS": "0", **settings}
    log = tmp / f"server-{len(list(tmp.glob('server-*.log')))}.log"
    with local_server(tmp / "study.toml", url, log, settings=env, preexec_fn=pin_server) as base:
        yield base
    if log.read_text().count("Traceback"):
        print(f"note: the server logged a traceback ({log})")


def fresh_database(tmp: Path, name: str, steps: int) -> tuple[str, float]:
    """A migrated SQLite file holding about ``steps`` learned steps; (url, seconds)."""
    url = f"sqlite:///{tmp / name}"
    upgrade(url)
    study = load_study(tmp / "study.toml")
    engine = make_engine(url)
    t0 = time.perf_counter()
    try:
        participants = max(1, round(steps / STEPS_PER_PARTICIPANT * 4 / 3))
        fill_study(session_factory(engine), study, participants=participants, seed=1)
    finally:
        engine.dispose()
    return url, time.perf_counter() - t0


def learned_steps(url: str) -> int:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            q = sa.select(sa.func.coalesce(sa.func.sum(Episode.n_steps), 0)).where(
                Episode.condition == "learned"
            )
            return int(conn.execute(q).scalar_one())
    finally:
        engine.dispose()


class FitPump:
    """Keeps a fit requested or running until stopped; measures how long fits ran."""

    def __init__(self, url: str, study_id: str) -> None:
        self.engine = make_engine(url)
        self.sessions = session_factory(self.engine)
        self.study_id = study_id
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            with self.sessions.begin() as s:
                busy = s.scalar(
                    sa.select(sa.func.count()).where(
                        TrainerRun.status.in_(("requested", "running"))
                    )
                )
                if not busy:
                    request_fit(s, self.study_id, requested_by="benchmark")
            self.stop.wait(0.05)

    def fit_seconds_within(self, start: datetime, end: datetime) -> tuple[float, int]:
        with self.sessions() as s:
            runs = s.scalars(sa.select(TrainerRun).where(TrainerRun.started_at.is_not(None)))
            total, n = 0.0, 0
            for r in runs:
                assert r.started_at is not None
                a, b = max(r.started_at, start), min(r.ended_at or end, end)
                if b > a:
                    total += (b - a).total_seconds()
                    n += 1
        return total, n


def bots(base: str, n: int, think_ms: float, seed: int) -> dict[str, Any]:
    return run_bots(
        base, n, "stubborn", concurrency=n, think_ms=think_ms, seed=seed, platform="bot",
        timeout_s=600,
    )  # fmt: skip


def _fits_running(pump: FitPump) -> int:
    with pump.sessions() as s:
        return int(
            s.scalar(
                sa.select(sa.func.count()).where(TrainerRun.status.in_(("requested", "running")))
            )
            or 0
        )


def _wait(pump: FitPump, running: bool) -> None:
    """Until a fit is under way (``running``) or none is left (not ``running``)."""
    deadline = time.monotonic() + 120
    while (_fits_running(pump) > 0) != running:
        if time.monotonic() > deadline:
            raise RuntimeError("the trainer did not start or finish a fit within 120 s")
        time.sleep(0.05)


def part_latency(tmp: Path, args: Any, pin: bool) -> dict[str, Any]:
    """Phases of the same bots, alternating no fit / fits running, ``args.rounds`` of
    each: the machine's drift (SQLite's commit latency here varies a lot from minute to
    minute) lands on both kinds alike. Reported: each phase, and per kind the median of
    the phases' percentiles."""
    from server.study.models.base import utcnow

    url, fill_s = fresh_database(tmp, "latency.db", args.fit_steps)
    steps = learned_steps(url)
    print(f"\nfit data: {steps} learned steps (filled in {fill_s:.1f} s)")
    out: dict[str, Any] = {"fit_steps": steps, "bots": args.bots, "think_ms": args.think_ms}
    study_id = load_study(tmp / "study.toml").id
    phases: list[dict[str, Any]] = []
    with serve(tmp, url, pin=pin, ASSISTLAB_TRAINER_POLL_SECONDS="0.2") as base:
        bots(base, 3, 0, seed=100)  # warm the engine caches
        pump = FitPump(url, study_id)
        for r in range(args.rounds):
            for loaded in (False, True):
                if loaded:  # fits back to back through the whole phase
                    pump = FitPump(url, study_id)
                    pump.thread.start()
                    _wait(pump, running=True)
                start = utcnow()
                summary = bots(base, args.bots, args.think_ms, seed=1 + r)
                end = utcnow()
                busy, n_fits = 0.0, 0
                if loaded:
                    pump.stop.set()
                    pump.thread.join()
                    busy, n_fits = pump.fit_seconds_within(start, end)
                    _wait(pump, running=False)
                window = (end - start).total_seconds()
                phases.append(
                    {
                        "kind": "fits running" if loaded else "no fit",
                        "round": r,
                        "window_s": window,
                        "fit_share": busy / window if window else 0.0,
                        "fits": n_fits,
                        **{
                            k: summary[k]
                            for k in (
                                "keys_sent",
                                "rtt_ms_p50",
                                "rtt_ms_p90",
                                "rtt_ms_p99",
                                "rtt_ms_max",
                                "lost_steps",
                                "errors",
                            )
                        },  # fmt: skip
                    }
                )
        with pump.sessions() as s:
            fits = sorted(
                r.fit_seconds
                for r in s.scalars(sa.select(TrainerRun).where(TrainerRun.status == "accepted"))
                if r.fit_seconds is not None
            )
        pump.engine.dispose()
    print(
        f"\nkeypress round trip, {args.bots} human-paced bots (think {args.think_ms:g} ms), "
        f"phases without and with fits of {steps} steps running back to back (one run)"
    )
    cols = ["phase", "keys", "p50 ms", "p90 ms", "p99 ms", "max ms", "fit share", "lost"]
    C.print_table(
        cols,
        [
            [
                f"{p['kind']} #{p['round'] + 1}",
                p["keys_sent"],
                p["rtt_ms_p50"],
                p["rtt_ms_p90"],
                p["rtt_ms_p99"],
                p["rtt_ms_max"],
                p["fit_share"],
                p["lost_steps"],
            ]
            for p in phases
        ],  # fmt: skip
        digits=[0, 0, 1, 1, 1, 1, 2, 0],
    )
    medians: dict[str, dict[str, float]] = {}
    for kind in ("no fit", "fits running"):
        mine = [p for p in phases if p["kind"] == kind]
        medians[kind] = {
            q: float(sorted(p[q] for p in mine)[len(mine) // 2])
            for q in ("rtt_ms_p50", "rtt_ms_p90", "rtt_ms_p99", "rtt_ms_max")
        }
    print("\nmedian over the phases of each kind")
    C.print_table(
        ["", "p50 ms", "p90 ms", "p99 ms", "max ms"],
        [[k, *v.values()] for k, v in medians.items()],
    )
    ratio = medians["fits running"]["rtt_ms_p99"] / medians["no fit"]["rtt_ms_p99"]
    fit_median = fits[len(fits) // 2] if fits else float("nan")
    print(f"p99 with fits / without: {ratio:.2f}; median fit {fit_median:.2f} s ({len(fits)} fits)")
    out.update(phases=phases, medians=medians, p99_ratio=ratio, fit_median_s=fit_median)
    return out


def part_swap(tmp: Path, size: int, pin: bool) -> dict[str, Any]:
    url, fill_s = fresh_database(tmp, f"swap-{size}.db", size)
    steps = learned_steps(url)
    study = load_study(tmp / "study.toml")
    row: dict[str, Any] = {"steps": steps, "fill_s": fill_s}
    with serve(tmp, url, pin=pin, ASSISTLAB_TRAINER="off") as base:
        bots(base, 2, 0, seed=200)  # warm
        stop = threading.Event()

        def play() -> None:  # bots start new episodes all the time
            async def loop() -> None:
                seed = 300
                while not stop.is_set():
                    await run_bots_async(
                        base, 4, "stubborn", concurrency=4, seed=seed, platform="bot"
                    )
                    seed += 1

            asyncio.run(loop())

        player = threading.Thread(target=play, daemon=True)
        player.start()
        engine = make_engine(url)
        db = Database(url)
        trainer = Trainer(db, study)
        t0 = time.perf_counter()
        run = trainer.run_now(requested_by="benchmark")
        wall = time.perf_counter() - t0
        if run is None or run.status != "accepted":
            raise RuntimeError(f"the fit did not store a version: {run and run.reason}")
        new = run.model_version
        served_at = None
        first_at = None
        deadline = time.monotonic() + 60
        with session_factory(engine)() as s:
            mv = s.get(ModelVersion, (study.id, new))
            assert mv is not None
            assert mv.activated_at is not None
            activated = mv.activated_at
        from server.admin.tokens import create_token  # /healthz tells admins the versions

        with session_factory(engine).begin() as s:
            admin = {"Authorization": f"Bearer {create_token(s, 'bench-trainer', 'read')[1]}"}
        while (served_at is None or first_at is None) and time.monotonic() < deadline:
            if served_at is None:
                models = httpx2.get(f"{base}/healthz", headers=admin, timeout=5).json()["models"]
                if models["learned"] == new:
                    served_at = datetime.now(activated.tzinfo)
            if first_at is None:
                with session_factory(engine)() as s:
                    first_at = s.scalar(
                        sa.select(sa.func.min(Episode.started_at)).where(
                            Episode.model_version == new
                        )
                    )
            time.sleep(0.02)
        stop.set()
        player.join(timeout=120)
        trainer.stop()
        db.dispose()
        engine.dispose()
    row.update(
        fit_s=run.fit_seconds,
        read_and_fit_s=wall,
        served_s=(served_at - activated).total_seconds() if served_at else None,
        first_episode_s=(first_at - activated).total_seconds() if first_at else None,
    )
    return row


def main() -> int:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--fit-steps", type=int, default=100_000)
    p.add_argument("--sizes", default="10000,100000,1000000")
    p.add_argument("--bots", type=int, default=20)
    p.add_argument("--think-ms", type=float, default=150.0)
    p.add_argument("--rounds", type=int, default=3, help="phases of each kind (default 3)")
    args = p.parse_args()
    if args.quick:
        args.fit_steps, args.sizes, args.bots, args.rounds = 3000, "2000", 3, 1
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    info = C.machine_info()
    C.print_machine(info)
    pin = not args.no_pin
    figures: dict[str, Any] = {"quick": args.quick, "machine": info, "command": sys.argv}
    with tempfile.TemporaryDirectory(prefix="bench-trainer-") as tmp_name:
        tmp = Path(tmp_name)
        (tmp / "study.toml").write_text(STUDY)
        figures["latency"] = part_latency(tmp, args, pin)
        swaps = [part_swap(tmp, size, pin) for size in sizes]
    figures["hot_swap"] = swaps
    print("\nhot-swap delay: fit committed -> served (/healthz) and -> first episode on it")
    C.print_table(
        ["stored steps", "fit s", "read+fit s", "served s", "first episode s"],
        [
            [s["steps"], s["fit_s"], s["read_and_fit_s"], s["served_s"], s["first_episode_s"]]
            for s in swaps
        ],
    )
    C.write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
