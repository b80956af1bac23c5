#!/usr/bin/env bash
# Bots in time through a live server with the trainer (issue 25's Must-show; docs/results.md,
# "Bots in time through a live server"). `bots_predict.sh [N] [predict|today]`:
# `assistlab serve` of a study on a fresh SQLite file, N bots (default 40) 150 ms away in
# 5 waves of N/5, the trainer fitting once after each wave (`assistlab trainer --once`:
# the study's trainer, the fit a researcher asks for), so that each wave is one DAgger
# round, as in `simulate --rounds 5`; then `assistlab results`.
# - predict (the default): docs/results/bots_predict.toml (maze, direct/timeopt/learned
#   within subject, planned steps, apply/response), bots twice as fast on the predicting
#   page (`--speed 2 --predict --catch-up`); the matching simulation is
#   docs/results/timing/predict-today-rtt150-speed2.json (predict.sh, the same flags).
# - today: docs/results/bots_today.toml (the same study on the page that waits for each
#   step, the study's defaults price/perceived), bots at human speed (`--rtt-ms 150`
#   alone); the matching simulation is docs/results/timing/new-rtt150-speed1.json
#   (timing.sh, `simulate --rtt-ms 150`).
# Writes docs/results/bots-<page>-N.txt (the bots' summaries, the results table and the
# rounds 1-4 pooled) and bots-<page>-N.json (`assistlab results --json`). About 13
# minutes on 2 cores for predict (40 or 80 bots: each wave plays at once), about twice
# that for today (human speed).
set -euo pipefail
cd "$(dirname "$0")/../.."
n=${1:-40}
page=${2:-predict}
case "$page" in
  predict) page_flags=(--speed 2 --predict --catch-up) ;;
  today) page_flags=() ;;
  *)
    echo "usage: $0 [N] [predict|today]" >&2
    exit 2
    ;;
esac
per_wave=$((n / 5))
study=docs/results/bots_$page.toml
tmp=$(mktemp -d)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
db="sqlite:///$tmp/bots.db"
out=docs/results/bots-$page-$n.txt
export ASSISTLAB_SECRET_KEY=${ASSISTLAB_SECRET_KEY:-bots-predict-rehearsal-only-not-a-real-secret}
# bots join from one address (no join limit); the model watcher looks every second; the
# trainer runs between the waves
ASSISTLAB_JOIN_RATE_LIMIT=off ASSISTLAB_TRAINER=off ASSISTLAB_MODEL_POLL_SECONDS=1 \
  assistlab serve --study "$study" --database-url "$db" --port "$port" > "$tmp/serve.log" 2>&1 &
serve=$!
trap 'kill "$serve" 2> /dev/null || true; wait "$serve" 2> /dev/null || true; rm -rf "$tmp"' EXIT
for _ in $(seq 1 120); do
  curl -sf "http://127.0.0.1:$port/healthz" > /dev/null && break
  sleep 0.5
done
: > "$out"
for wave in 0 1 2 3 4; do
  assistlab bots --url "http://127.0.0.1:$port" --n "$per_wave" --concurrency "$per_wave" \
    --seed $((11 + wave)) --platform bot --population boltzmann \
    --rtt-ms 150 "${page_flags[@]}" > "$tmp/bots-$wave.json" || true
  python3 - "$tmp/bots-$wave.json" "$wave" >> "$out" << 'PY'
import json, sys
s = json.load(open(sys.argv[1]))
keys = ("ok", "completed", "episodes", "steps", "keys_sent", "lost_steps", "predicted",
        "too_fast", "errors", "seconds")
print(f"wave {sys.argv[2]}:", {k: s[k] for k in keys}, s["error_samples"][:2])
if not s["ok"]:
    sys.exit(1)
PY
  if [ "$wave" -lt 4 ]; then
    # one DAgger iteration on everything so far; the server serves it within a second
    assistlab trainer --once --study "$study" --database-url "$db" > "$tmp/fit-$wave.json"
    python3 -c 'import json, sys; r = json.load(open(sys.argv[1])); print("fit after wave", sys.argv[2], {k: r.get(k) for k in ("status", "model_version", "n_episodes", "reason")})' "$tmp/fit-$wave.json" "$wave" >> "$out"
    sleep 3
  fi
done
assistlab results --study "$study" --database-url "$db" --include-bots \
  --json "docs/results/bots-$page-$n.json" >> "$out"
# learned - direct over rounds 1 to 4 pooled, paired per participant (the results table
# pairs within a round: 8 pairs a round)
python3 - "$tmp/bots.db" "$tmp"/bots-[1234].json >> "$out" << 'PY'
import json, sqlite3, sys
import numpy as np
from server.engine.simulate import ci95
db = sqlite3.connect(sys.argv[1])
later = {b["participant"] for f in sys.argv[2:] for b in json.load(open(f))["per_bot"]}
by: dict[str, dict[str, list[float]]] = {}
for p, c, cost in db.execute(
    "select participant_id, condition, user_cost from episode where practice = 0"
    " and outcome in ('reached', 'step_limit')"
):
    if p in later:
        by.setdefault(p, {}).setdefault(c, []).append(cost)
print(f"\nrounds 1-4 pooled ({len(by)} participants, paired per participant):")
for c in ("timeopt", "learned"):
    d = np.array([np.mean(v[c]) - np.mean(v["direct"]) for v in by.values() if c in v and "direct" in v])
    lo, hi = ci95(d)
    cost = np.mean([x for v in by.values() for x in v.get(c, [])])
    print(f"  {c}: mean cost {cost:.2f}, {c} - direct {d.mean():+.2f} [{lo:+.2f}, {hi:+.2f}], {d.size} pairs")
print(f"  direct: mean cost {np.mean([x for v in by.values() for x in v['direct']]):.2f}")
PY
cat "$out"
