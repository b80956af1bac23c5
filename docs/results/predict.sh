#!/usr/bin/env bash
# A page that draws before the server answers (docs/results.md, "What the worker saw"):
# the runs of docs/results/timing.sh (boltzmann, maze, 5 rounds of 40, seed 11, issue 12's
# features) on the page the simulator can play with `--predict --catch-up` (each key's
# step drawn when it is pressed, from the plan the server sent with the step before; keys
# sent as they are pressed; drawing faster while keys wait), at 150 and 300 ms, for a
# typist at human speed and one twice as fast, with today's reading (apply, response) and
# the new one (price, perceived); and the predicting page without catch-up.
# About 6 minutes on one core. Run after timing.sh (the table reads its runs too); writes
# docs/results/timing/predict-*.json and regenerates docs/results/timing.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=docs/results/timing_common.sh
. docs/results/timing_common.sh
for speed in 1 2; do
  for rtt in 150 300; do
    run "predict-today-rtt$rtt-speed$speed" --rtt-ms "$rtt" --speed "$speed" --predict --catch-up --typed-ahead apply --unseen response
    run "predict-new-rtt$rtt-speed$speed" --rtt-ms "$rtt" --speed "$speed" --predict --catch-up --typed-ahead price --unseen perceived
  done
  run "predict-nocatchup-speed$speed" --rtt-ms 150 --speed "$speed" --predict --typed-ahead apply --unseen response
done
# the bound: a page that draws every step in 1 ms, at 150 ms and with no round trip
for rtt in 150 0; do
  python3 docs/results/instant_page.py simulate "${base[@]}" --rtt-ms "$rtt" --speed 2 \
    --typed-ahead price --json "$out/instant-rtt$rtt-speed2.json" > /dev/null
done
python3 docs/results/timing_table.py "$out" > docs/results/timing.md
echo "wrote $out/predict-*.json and docs/results/timing.md"
