"""Load benchmark: N websocket clients at a human key rate against one real app process.

Starts ``python -m server.cli serve --workers 1`` on 127.0.0.1 (a fresh SQLite file, or
with ``--database-url postgresql://...`` a fresh database ``assistlab_load_<hex>`` on
that server, dropped afterwards; ``serve`` migrates it), with a study file written for
the benchmark (``open`` and ``corridors`` under ``timeopt`` / ``prior``, enough trials
per participant that nobody runs out, the trainer off). Then ``--client-procs``
separate processes (benchmarks/_load_client.py) run ``--clients`` light clients between
them: each joins and consents over HTTP at its slot in a ramp before the measured
window, opens ``/ws``, sends ``hello`` and presses scripted keys (a time-optimal key per
state, looked up, not thought) at ``--rate`` keys per second, each interval jittered by
±50%, the next key once the last one's ``step`` is back. For ``--seconds`` the clients
time each key fresh in the window: key -> ``step`` and key -> ``ack``. Afterwards the
database is checked against what the clients sent and were acknowledged: an acked key
not stored is *lost*; a key stored twice, in an episode it was not sent in, or as
another key is *doubled*.

The same clients, N and rate then run against a minimal FastAPI/uvicorn websocket echo
(benchmarks/_echo_server.py: ``assistlab serve``'s own uvicorn settings, serving an app
that answers each key with a ``step`` and an ``ack`` at once), and our keys/s and p99
are printed as ratios to it. The server's CPU and memory over the window come from
``/proc/<pid>``, and ``steal %`` is the share of the server's core that the hypervisor
gave to another guest meanwhile (``/proc/stat``). Server CPU plus steal near 100 means
a saturated core. The last line is::

    clients=N keys_per_s=X step_p99_ms=Y ack_p99_ms=Z lost_steps=L doubled_steps=D echo_ratio=R

``--pauses`` also puts a probe on each server's import path
(benchmarks/_pause_probe/sitecustomize.py) and prints, for the window, the garbage
collections by generation (count, total and longest) and the times a thread of the
server that sleeps 5 ms at a time woke more than 10 ms late: moments when the whole
process stood still. ``--set NAME=VALUE`` (repeatable) runs the app server (not the
echo) with the setting ``NAME`` (docs/settings.md), e.g. ``--set write_batch_ms=10``.

``--rtt-ms R`` puts every client ``R`` ms away: a delay on the link, held in the clients
themselves (benchmarks/_load_client.py ``_Lag``: every byte each way waits ``R / 2`` ms,
in order, the upgrade included; the HTTP join before it is not delayed). In the client
rather than through a proxy (tests/helpers/delay.py, which the browser tests use)
because here the proxy would be the bottleneck: a third process relaying every frame of
hundreds of sockets on a two-core machine, whose own lag and CPU would land in the
figures of the server under test. The step and ack times then include the round trip;
each client still presses its next key once the last key's step is back.

On Linux the servers are pinned to core 1 and the clients (and this process) to core 0
(``--no-pin``: nothing is pinned). Everything runs on loopback and stops by itself;
the servers and client processes are killed when this script ends, Ctrl-C included
(and, through PR_SET_PDEATHSIG, if it is killed).

Usage: python benchmarks/load.py [--clients N] [--rate R] [--seconds T]
       [--database-url URL] [--client-procs P] [--join-rate J] [--settle S]
       [--pauses] [--set NAME=VALUE ...] [--rtt-ms R] [--json PATH] [--quick] [--no-pin]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import secrets
import selectors
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
sys.path.insert(0, str(BENCH))
sys.path.insert(1, str(ROOT))  # this checkout's server, not an installed one
import _common as C  # noqa: E402  (pins to one core before numpy loads)

from server.bots.local import free_port  # noqa: E402

MAPS = ("open", "corridors")
JITTER = 0.5  # each interval is uniform in (1 +- JITTER) / rate
SETTLE_S = 10.0  # between the last join and the measured window (--settle)
DRAIN_S = 3.0  # after the window: the longest wait for the last acks
ANSWER_TIMEOUT_S = 10.0  # a client gives up on a key (or a join) after this long
START_TIMEOUT_S = 90.0  # a server or client process must be up within this
MIN_KEYS_PER_TRIAL = 3  # sizes the study so that no client runs out of trials
FINAL = (
    "clients={clients} keys_per_s={keys_per_s:.1f} step_p99_ms={step_p99:.1f} "
    "ack_p99_ms={ack_p99:.1f} lost_steps={lost} doubled_steps={doubled} echo_ratio={ratio:.3f}"
)


@dataclass(frozen=True)
class Plan:
    """One run's shape, shared by both servers."""

    clients: int
    rate: float
    seconds: float
    ramp_s: float
    settle_s: float
    client_procs: int
    pin: bool
    run_id: str
    pauses: bool = False  # the pause probe in the servers
    input_log: bool = False  # clients also send the page's input log (``inputs``)
    settings: tuple[tuple[str, str], ...] = ()  # --set, for the app server
    rtt_ms: float = 0.0  # --rtt-ms: the link's round trip, held in the clients

    @property
    def offered(self) -> float:
        return self.clients * self.rate

    @property
    def trials(self) -> int:
        span = self.ramp_s + self.settle_s + self.seconds + DRAIN_S
        return math.ceil(self.rate * (1 + JITTER) * span / MIN_KEYS_PER_TRIAL) + 5


def study_toml(plan: Plan) -> str:
    maps = ", ".join(f'"{m}"' for m in MAPS)
    return f"""id = "bench-load"
name = "load benchmark"
maps = [{maps}]
conditions = ["timeopt", "prior"]
trials_per_participant = {plan.trials}
practice_trials = 1

[training]
enabled = false
"""


# --- child processes ------------------------------------------------------------------

_CHILDREN: list[subprocess.Popen[bytes]] = []


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when this script dies, even by SIGKILL."""
    with suppress(OSError, AttributeError):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def spawn(
    cmd: list[str],
    *,
    log: Path,
    core: int | None,
    pipes: bool = False,
    path: tuple[Path, ...] = (),
    extra_env: dict[str, str] | None = None,
) -> subprocess.Popen[bytes]:
    """A child in a session of its own (Ctrl-C reaches only this script, which then
    stops it), on ``core`` if given, with ``path`` and this checkout first on its import
    path and ``extra_env`` in its environment."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ASSISTLAB_")}
    env.pop("DATABASE_URL", None)
    env.pop("LOAD_PAUSE_LOG", None)
    first = [str(p) for p in (*path, ROOT)]
    env["PYTHONPATH"] = os.pathsep.join([*first, *filter(None, [env.get("PYTHONPATH")])])
    # every client joins from 127.0.0.1: the per-address join limit would refuse them
    env.update(
        ASSISTLAB_WORKERS="1",
        ASSISTLAB_TRAINER="off",
        ASSISTLAB_JOIN_RATE_LIMIT="off",
        **(extra_env or {}),
    )

    def before_exec() -> None:
        _die_with_parent()
        if core is not None:
            with suppress(OSError, AttributeError):
                os.sched_setaffinity(0, {core})

    with log.open("ab") as out:
        proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE if pipes else subprocess.DEVNULL,
            stdout=subprocess.PIPE if pipes else out,
            stderr=out,
            start_new_session=True,
            preexec_fn=before_exec,
        )
    _CHILDREN.append(proc)
    return proc


def stop(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> None:
    """SIGTERM to the child's process group, then SIGKILL if it is not gone in time."""
    if proc.poll() is None:
        with suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            with suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if proc in _CHILDREN:
        _CHILDREN.remove(proc)


def stop_all() -> None:
    for proc in list(_CHILDREN):
        stop(proc, timeout=5.0)


def _terminate(signum: int, _frame: Any) -> None:
    raise SystemExit(128 + signum)  # run the finally blocks, which stop the children


# --- the servers ----------------------------------------------------------------------


@dataclass
class Server:
    kind: str  # "assistlab" or "echo"
    url: str
    proc: subprocess.Popen[bytes]
    log: Path
    pauses: Path | None = None  # the pause probe's log (--pauses)


@contextmanager
def server(kind: str, database_url: str, study: Path, tmp: Path, plan: Plan) -> Iterator[Server]:
    """``assistlab serve --workers 1`` (or the echo in its clothes) on a free loopback
    port; yields once ``/healthz`` answers, stops it (gracefully first) afterwards."""
    port = free_port()
    entry = ["-m", "server.cli"] if kind == "assistlab" else [str(BENCH / "_echo_server.py")]
    cmd = [sys.executable, *entry, "serve", "--host", "127.0.0.1", "--port", str(port)]
    cmd += ["--database-url", database_url, "--study", str(study), "--workers", "1"]
    log = tmp / f"{kind}.log"
    env = {f"ASSISTLAB_{k.upper()}": v for k, v in plan.settings} if kind == "assistlab" else {}
    pauses = tmp / f"{kind}-pauses.log" if plan.pauses else None
    if pauses is not None:
        env["LOAD_PAUSE_LOG"] = str(pauses)
    probe = (BENCH / "_pause_probe",) if pauses is not None else ()
    proc = spawn(cmd, log=log, core=1 if plan.pin else None, path=probe, extra_env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(url, proc, log, echo=kind == "echo")
        yield Server(kind, url, proc, log, pauses)
    finally:
        stop(proc)


def _wait_healthy(url: str, proc: subprocess.Popen[bytes], log: Path, *, echo: bool) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(f"{url}/healthz", timeout=1) as r:
                body = json.loads(r.read() or b"{}")
                if r.status == 200:
                    break
        except (OSError, ValueError):
            pass  # not up yet (refused, or a half-written answer): look again
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"no /healthz in {START_TIMEOUT_S:.0f} s:\n{log.read_text()[-3000:]}"
            )
        time.sleep(0.1)
    if bool(body.get("echo")) != echo:
        raise RuntimeError(
            f"{url}/healthz answered {body}: the echo app was {'not ' if echo else ''}served "
            "(benchmarks/_echo_server.py replaces the app in every uvicorn.Config)"
        )


@dataclass(frozen=True)
class Usage:
    """A process's CPU time and memory, from /proc."""

    cpu_s: float
    rss_mb: float
    peak_mb: float
    at: float


def usage(pid: int) -> Usage | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    mem = {
        line.split(":")[0]: int(line.split()[1]) / 1024.0
        for line in status.splitlines()
        if line.startswith(("VmRSS:", "VmHWM:"))
    }
    return Usage(cpu, mem.get("VmRSS", math.nan), mem.get("VmHWM", math.nan), time.time())


def core_ticks(core: int | None) -> tuple[int, int] | None:
    """(stolen, all) clock ticks of ``core`` (every core: None) from /proc/stat: time the
    hypervisor gave another guest while this one wanted the CPU (the "steal" column)."""
    label = "cpu" if core is None else f"cpu{core}"
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        if fields and fields[0] == label and len(fields) > 8:
            ticks = [int(v) for v in fields[1:9]]  # user .. steal
            return ticks[7], sum(ticks)
    return None


# --- the clients ----------------------------------------------------------------------


def run_clients(srv: Server, plan: Plan, tmp: Path) -> dict[str, Any]:
    """Start the client processes, give them one start time, sample the server over the
    window, collect what they wrote."""
    ws_url = srv.url.replace("http://", "ws://", 1) + "/ws"
    procs, outs = [], []
    for p in range(plan.client_procs):
        out = tmp / f"{srv.kind}-clients-{p}.json"
        spec = {
            "url": srv.url,
            "ws_url": ws_url,
            "indexes": list(range(p, plan.clients, plan.client_procs)),
            "n_total": plan.clients,
            "run_id": f"{plan.run_id}-{srv.kind}",
            "rate": plan.rate,
            "jitter": JITTER,
            "input_log": plan.input_log,
            "rtt_ms": plan.rtt_ms,
            "ramp_s": plan.ramp_s,
            "settle_s": plan.settle_s,
            "seconds": plan.seconds,
            "drain_s": DRAIN_S,
            "answer_timeout_s": ANSWER_TIMEOUT_S,
            "seed": 0,
            "maps": list(MAPS),
            "out": str(out),
        }
        spec_path = tmp / f"{srv.kind}-spec-{p}.json"
        spec_path.write_text(json.dumps(spec))
        cmd = [sys.executable, str(BENCH / "_load_client.py"), str(spec_path)]
        log = tmp / f"{srv.kind}-clients-{p}.log"
        procs.append(spawn(cmd, log=log, core=0 if plan.pin else None, pipes=True))
        outs.append((out, log))
    try:
        _wait_ready(procs, [log for _, log in outs])
        start = time.time() + 0.2
        for proc in procs:
            assert proc.stdin is not None
            proc.stdin.write(f"{start!r}\n".encode())
            proc.stdin.close()
        t0 = start + plan.ramp_s + plan.settle_s
        t1 = t0 + plan.seconds
        time.sleep(max(0.0, t0 - time.time()))
        before, stolen_before = usage(srv.proc.pid), core_ticks(1 if plan.pin else None)
        time.sleep(max(0.0, t1 - time.time()))
        after, stolen_after = usage(srv.proc.pid), core_ticks(1 if plan.pin else None)
        deadline = t1 + DRAIN_S + ANSWER_TIMEOUT_S + 30.0
        for proc in procs:
            try:
                proc.wait(timeout=max(1.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                stop(proc)
                raise RuntimeError(f"a client process did not end by itself ({srv.kind})") from None
    finally:
        for proc in procs:
            stop(proc)
    results = []
    for out, log in outs:
        if not out.exists():
            raise RuntimeError(f"a client process wrote nothing:\n{log.read_text()[-3000:]}")
        results.append(json.loads(out.read_text()))
    steal = math.nan
    if stolen_before is not None and stolen_after is not None:
        ticks = stolen_after[1] - stolen_before[1]
        steal = 100.0 * (stolen_after[0] - stolen_before[0]) / ticks if ticks > 0 else math.nan
    paused = read_pauses(srv.pauses, t0, t1) if srv.pauses is not None else None
    return {
        "procs": results,
        "server_before": before,
        "server_after": after,
        "steal": steal,
        "pauses": paused,
    }


def read_pauses(log: Path, t0: float, t1: float) -> dict[str, Any]:
    """The pause probe's lines of the window ``[t0, t1]``: collections by generation and
    late wake-ups (benchmarks/_pause_probe/sitecustomize.py)."""
    gcs: dict[int, list[float]] = {0: [], 1: [], 2: []}
    late: list[float] = []
    lines = log.read_text().splitlines() if log.exists() else []
    for line in lines:
        kind, *fields = line.split()
        if not fields or not t0 <= float(fields[0]) <= t1:
            continue
        if kind == "gc":
            gcs[int(fields[1])].append(float(fields[2]))
        elif kind == "late":
            late.append(float(fields[1]))
    return {
        "probe_lines": len(lines),
        "late_wakeups": len(late),
        "late_max_ms": max(late, default=0.0),
        "gc": {
            str(g): {"n": len(v), "total_ms": sum(v), "max_ms": max(v, default=0.0)}
            for g, v in gcs.items()
        },
    }


def _wait_ready(procs: list[subprocess.Popen[bytes]], logs: list[Path]) -> None:
    """Block until every client process printed ``ready`` (imports and key tables done)."""
    sel = selectors.DefaultSelector()
    for proc in procs:
        assert proc.stdout is not None
        sel.register(proc.stdout, selectors.EVENT_READ, proc)
    waiting = set(procs)
    deadline = time.monotonic() + START_TIMEOUT_S
    while waiting:
        left = deadline - time.monotonic()
        if left <= 0:
            raise RuntimeError(f"client processes not ready in {START_TIMEOUT_S:.0f} s")
        for key, _ in sel.select(timeout=left):
            proc = key.data
            line = proc.stdout.readline()
            if line.strip() == b"ready":
                waiting.discard(proc)
                sel.unregister(proc.stdout)
            elif not line:
                i = procs.index(proc)
                raise RuntimeError(f"a client process died:\n{logs[i].read_text()[-3000:]}")
    sel.close()


# --- figures --------------------------------------------------------------------------


def summarise(kind: str, raw: dict[str, Any], plan: Plan, t0: float) -> dict[str, Any]:
    """One server's figures from its clients' results and the /proc samples."""
    clients = [c for proc in raw["procs"] for c in proc["clients"]]
    step = C.percentiles([v for c in clients for v in c["step_ms"]])
    ack = C.percentiles([v for c in clients for v in c["ack_ms"]])
    before, after = raw["server_before"], raw["server_after"]
    cpu = rss = peak = math.nan
    if before is not None and after is not None and after.at > before.at:
        cpu = 100.0 * (after.cpu_s - before.cpu_s) / (after.at - before.at)
        rss, peak = after.rss_mb, after.peak_mb
    errors = [f"{c['worker_id']}: {e}" for c in clients for e in c["errors"]]
    counts = {
        name: sum(int(c[name]) for c in clients)
        for name in (
            "keys_sent",
            "keys_in_window",
            "resent",
            "too_fast",
            "rate_limited",
            "write_failed",
            "mismatch",
            "client_lost",
            "unacked_at_end",
            "inputs_sent",
            "logged",
        )
    }
    return {
        "server": kind,
        "clients": len(clients),
        "joined": sum(1 for c in clients if c["participant"]),
        "playing_at_t0": sum(1 for c in clients if c["playing_at"] and c["playing_at"] <= t0),
        "offered_keys_per_s": plan.offered,
        "keys_per_s": step["n"] / plan.seconds,
        "step_ms": step,
        "ack_ms": ack,
        "server_cpu_pct": cpu,
        "server_core_steal_pct": raw["steal"],
        "server_rss_mb": rss,
        "server_peak_rss_mb": peak,
        "client_cpu_pct": [proc["cpu_pct"] for proc in raw["procs"]],
        "reconnects": sum(max(0, int(c["connections"]) - 1) for c in clients),
        **counts,
        "errors": len(errors),
        "error_samples": errors[:5],
        "pauses": raw.get("pauses"),
    }


def check_database(database_url: str, raw: dict[str, Any]) -> dict[str, Any]:
    """What the clients sent and were acknowledged, against the ``step`` table."""
    import sqlalchemy as sa

    from server.db import readonly_session
    from server.study.models.study import Episode, Keydown, Step

    clients = [c for proc in raw["procs"] for c in proc["clients"]]
    participants = [c["participant"] for c in clients if c["participant"]]
    sent: dict[tuple[str, int], int] = {}
    acked: dict[str, int] = {}
    for c in clients:
        for episode, book in c["ledger"].items():
            acked[episode] = max(acked.get(episode, -1), int(book["acked"]))
            for seq, key in book["keys"].items():
                sent[(episode, int(seq))] = int(key)
    stored: dict[tuple[str, int], list[int]] = {}
    with readonly_session(database_url) as session:
        for i in range(0, len(participants), 500):
            query = (
                sa.select(Step.episode_id, Step.seq, Step.key)
                .join(Episode, Episode.id == Step.episode_id)
                .where(Episode.participant_id.in_(participants[i : i + 500]))
            )
            for episode, seq, key in session.execute(query):
                stored.setdefault((episode, seq), []).append(key)
        keydowns = 0
        for i in range(0, len(participants), 500):
            count = (
                sa.select(sa.func.count())
                .select_from(Keydown)
                .join(Episode, Episode.id == Keydown.episode_id)
                .where(Episode.participant_id.in_(participants[i : i + 500]))
            )
            keydowns += int(session.scalar(count) or 0)
    acked_keys = [k for k in sent if k[1] <= acked.get(k[0], -1)]
    lost = sum(1 for k in acked_keys if k not in stored)
    twice = sum(len(keys) - 1 for keys in stored.values())
    not_sent = sum(1 for k in stored if k not in sent)
    other_key = sum(1 for k, keys in stored.items() if k in sent and keys[0] != sent[k])
    return {
        "keys_sent": len(sent),
        "keys_acked": len(acked_keys),
        "rows_stored": sum(len(keys) for keys in stored.values()),
        "stored_not_acked": sum(1 for k in stored if k in sent and k[1] > acked.get(k[0], -1)),
        "lost": lost,
        "doubled": twice + not_sent + other_key,
        "stored_twice": twice,
        "stored_not_sent": not_sent,
        "stored_other_key": other_key,
        "keydowns_stored": keydowns,  # --input-log: the page's log, one per fresh key
    }


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) and math.isfinite(b) else math.nan


def print_report(rows: list[dict[str, Any]], db: dict[str, Any], backend: str) -> None:
    print("\nkey -> step and key -> ack, ms (keys first sent in the window); server from /proc")
    C.print_table(
        [
            "server",
            "clients",
            "playing",
            "keys",
            "keys/s",
            "offered",
            "step p50",
            "p99",
            "max",
            "ack p50",
            "p99",
            "max",
            "cpu %",
            "cpu ms/key",
            "steal %",
            "rss MB",
            "client cpu %",
            "errors",
        ],
        [
            [
                r["server"],
                r["clients"],
                r["playing_at_t0"],
                r["step_ms"]["n"],
                r["keys_per_s"],
                r["offered_keys_per_s"],
                r["step_ms"]["p50"],
                r["step_ms"]["p99"],
                r["step_ms"]["max"],
                r["ack_ms"]["p50"],
                r["ack_ms"]["p99"],
                r["ack_ms"]["max"],
                r["server_cpu_pct"],
                r["server_cpu_pct"] * 10.0 / r["keys_per_s"] if r["keys_per_s"] else math.nan,
                r["server_core_steal_pct"],
                r["server_rss_mb"],
                "+".join(C.fmt(v, 0) for v in r["client_cpu_pct"]),
                r["errors"],
            ]
            for r in rows
        ],
        digits=[0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 2, 0, 1, 0, 0],
    )
    print(
        f"\ndatabase check ({backend}): {db['keys_sent']:,} keys sent, {db['keys_acked']:,} "
        f"acked, {db['rows_stored']:,} rows stored; lost {db['lost']} (acked, not stored); "
        f"doubled {db['doubled']} ({db['stored_twice']} stored twice, {db['stored_not_sent']} "
        f"not sent in that episode, {db['stored_other_key']} another key); "
        f"{db['stored_not_acked']} stored but not acked at the end; "
        f"{db['keydowns_stored']:,} keydowns of the input log stored"
    )
    for r in rows:
        print(
            f"{r['server']} protocol: resent {r['resent']}, too_fast {r['too_fast']}, "
            f"rate_limited {r['rate_limited']}, write_failed {r['write_failed']}, "
            f"mismatched {r['mismatch']}, reconnects {r['reconnects']}, "
            f"unacked at the end {r['unacked_at_end']}, inputs frames sent {r['inputs_sent']} "
            f"(logged {r['logged']}), server RSS peak "
            f"{C.fmt(r['server_peak_rss_mb'])} MB"
        )
        if r["error_samples"]:
            print(f"{r['server']} first errors: {r['error_samples']}")
        paused = r.get("pauses")
        if paused is not None:
            gcs = ", ".join(
                f"gen{g} {v['n']} ({v['total_ms']:.0f} ms, longest {v['max_ms']:.1f})"
                for g, v in paused["gc"].items()
            )
            print(
                f"{r['server']} pauses in the window: {paused['late_wakeups']} wake-ups over "
                f"10 ms late (longest {paused['late_max_ms']:.1f} ms); collections: {gcs}"
            )
            if not paused["probe_lines"]:
                print(f"{r['server']} pauses: the probe wrote nothing (a sitecustomize ahead?)")


def main() -> int:
    p = C.parser(__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, help="websocket clients (default 50; --quick 4)")
    p.add_argument("--rate", type=float, default=4.0, help="keys per second per client (4)")
    p.add_argument("--seconds", type=float, help="measured window, s (default 30; --quick 4)")
    p.add_argument("--database-url", help="postgresql://... (a fresh database on that server)")
    p.add_argument("--client-procs", type=int, default=1, help="client processes (1)")
    p.add_argument(
        "--join-rate",
        type=float,
        default=20.0,
        help="joins per second in the ramp before the window (20: 500 clients in 25 s)",
    )
    p.add_argument(
        "--settle",
        type=float,
        help=f"seconds between the ramp's last join and the window ({SETTLE_S:g}; --quick 1)",
    )
    p.add_argument(
        "--pauses",
        action="store_true",
        help="probe the servers for collections and stalls (benchmarks/_pause_probe)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a setting of the app server (docs/settings.md), e.g. write_batch_ms=10",
    )
    p.add_argument(
        "--input-log",
        action="store_true",
        help="clients also send the page's input log: every key a keydown, in an inputs "
        "frame every second, as the study page does (docs/protocol.md)",
    )
    p.add_argument(
        "--rtt-ms",
        type=float,
        default=0.0,
        metavar="R",
        help="every client R ms away: each frame waits R/2 ms each way in the clients "
        "(0: none; MTurk workers are 50 to 300 ms away)",
    )
    p.add_argument(
        "--no-echo",
        action="store_true",
        help="skip the echo server's run (no ratios; for quick comparisons of the app)",
    )
    args = p.parse_args()
    clients = args.clients if args.clients is not None else (4 if args.quick else 50)
    seconds = args.seconds if args.seconds is not None else (4.0 if args.quick else 30.0)
    if args.settle is None:
        args.settle = 1.0 if args.quick else SETTLE_S
    if clients < 1 or not args.rate > 0 or not seconds > 0 or args.client_procs < 1:
        p.error("--clients and --client-procs must be >= 1, --rate and --seconds > 0")
    if not args.join_rate > 0 or args.settle < 0:
        p.error("--join-rate must be > 0 and --settle >= 0")
    if not 0 <= args.rtt_ms < math.inf:
        p.error(f"--rtt-ms must be a number of ms >= 0, got {args.rtt_ms}")
    from server.config import Settings

    chosen = []
    for item in args.set:
        name, eq, value = item.partition("=")
        if not eq or name not in Settings.model_fields:
            p.error(
                f"--set wants NAME=VALUE with NAME a setting of docs/settings.md, got "
                f"{item!r}; e.g. write_batch_ms=10, game_threads=2"
            )
        chosen.append((name, value))
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started with &
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGHUP, _terminate)
    plan = Plan(
        clients=clients,
        rate=args.rate,
        seconds=seconds,
        ramp_s=max(0.5 if args.quick else 1.0, clients / args.join_rate),
        settle_s=args.settle,
        client_procs=min(args.client_procs, clients),
        pin=not args.no_pin and (os.cpu_count() or 1) > 1,
        run_id=secrets.token_hex(4),
        pauses=args.pauses,
        input_log=args.input_log,
        settings=tuple(chosen),
        rtt_ms=args.rtt_ms,
    )
    info = C.machine_info()
    if not args.quick:
        info["speed_check_s"] = C.speed_check()
    C.print_machine(info)
    if "speed_check_s" in info:
        print(f"speed check: a 10M-iteration Python loop took {info['speed_check_s']:.2f} s")
    try:
        return _run(plan, args, info)
    except KeyboardInterrupt:
        print("interrupted: stopping the servers and clients", file=sys.stderr)
        return 130
    finally:
        stop_all()


def _run(plan: Plan, args: argparse.Namespace, info: dict[str, Any]) -> int:
    backend = "postgresql" if (args.database_url or "").startswith("postgres") else "sqlite"
    where = "servers on core 1, clients on core 0" if plan.pin else "nothing pinned"
    print(
        f"load: {plan.clients} clients x {plan.rate:g} keys/s (intervals +-{JITTER:.0%}), "
        f"offered {plan.offered:g} keys/s, window {plan.seconds:g} s after a ramp of "
        f"{plan.ramp_s:g} s + {plan.settle_s:g} s; {plan.client_procs} client process(es), "
        f"one app process (--workers 1), {where}; study: {', '.join(MAPS)} under "
        f"timeopt/prior, 1 practice + {plan.trials} trials each; database {backend}"
        + (f"; every client {plan.rtt_ms:g} ms away (held in the clients)" if plan.rtt_ms else ""),
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="bench-load-") as d:
        tmp = Path(d)
        study = tmp / "study.toml"
        study.write_text(study_toml(plan))
        with _database(args.database_url, tmp) as db_url:
            t_start = time.time()
            with server("assistlab", db_url, study, tmp, plan) as srv:
                ours_raw = run_clients(srv, plan, tmp)
            server_log = (tmp / "assistlab.log").read_text(errors="replace")
            tracebacks = server_log.count("Traceback")
            writer_lines = [ln for ln in server_log.splitlines() if "keypress writer:" in ln]
            db = check_database(db_url, ours_raw)
        ours = summarise("assistlab", ours_raw, plan, _t0(ours_raw, t_start))
        echo: dict[str, Any] | None = None
        if not args.no_echo:
            with server("echo", f"sqlite:///{tmp / 'echo.db'}", study, tmp, plan) as srv:
                echo_raw = run_clients(srv, plan, tmp)
            echo = summarise("echo", echo_raw, plan, _t0(echo_raw, t_start))
    print_report([ours] if echo is None else [ours, echo], db, backend)
    for line in writer_lines:  # the server's own account of its writer (every 10 s)
        print("server:", line.split("keypress writer:", 1)[1].strip())
    if tracebacks:
        print(f"note: the server logged {tracebacks} traceback(s)")
    if "speed_check_s" in info:
        info["speed_check_end_s"] = C.speed_check()
        print(
            f"speed check: {info['speed_check_s']:.2f} s before the runs, "
            f"{info['speed_check_end_s']:.2f} s after them"
        )
    ratio = step_ratio = ack_ratio = math.nan
    if echo is not None:
        ratio = _ratio(ours["keys_per_s"], echo["keys_per_s"])
        step_ratio = _ratio(ours["step_ms"]["p99"], echo["step_ms"]["p99"])
        ack_ratio = _ratio(ours["ack_ms"]["p99"], echo["ack_ms"]["p99"])
        print(
            f"ratios to the echo server at the same offered load: keys/s {ratio:.3f}, "
            f"step p99 {step_ratio:.2f}, ack p99 {ack_ratio:.2f}"
        )
    C.write_json(
        args.json,
        {
            "benchmark": "load",
            "quick": args.quick,
            "machine": info,
            "plan": plan.__dict__ | {"offered": plan.offered, "trials": plan.trials},
            "backend": backend,
            "assistlab": ours,
            "echo": echo,
            "database": db,
            "server_tracebacks": tracebacks,
            "echo_ratio": ratio,
            "step_p99_ratio": step_ratio,
            "ack_p99_ratio": ack_ratio,
        },
    )
    print(
        FINAL.format(
            clients=plan.clients,
            keys_per_s=ours["keys_per_s"],
            step_p99=ours["step_ms"]["p99"],
            ack_p99=ours["ack_ms"]["p99"],
            lost=db["lost"],
            doubled=db["doubled"],
            ratio=ratio,
        ),
        flush=True,
    )
    return 0 if db["lost"] == 0 and db["doubled"] == 0 and ours["step_ms"]["n"] > 0 else 1


def _t0(raw: dict[str, Any], fallback: float) -> float:
    windows = [proc["window"]["t0"] for proc in raw["procs"]]
    return min(windows) if windows else fallback


@contextmanager
def _database(url: str | None, tmp: Path) -> Iterator[str]:
    """A fresh SQLite file, a fresh database on a PostgreSQL server, or ``url`` as is."""
    if url is None:
        yield f"sqlite:///{tmp / 'load.db'}"
    elif url.startswith("postgres"):
        from server.db import fresh_postgres_database

        with fresh_postgres_database(url, "assistlab_load") as fresh:
            yield fresh
    else:
        yield url


if __name__ == "__main__":
    raise SystemExit(main())
