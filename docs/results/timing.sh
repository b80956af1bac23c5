#!/usr/bin/env bash
# What the worker saw (docs/results.md): the boltzmann population (it accepts every
# switch it sees) on the maze, 5 rounds of 40, seed 11, with users in time
# (docs/users.md, "Timing") at round trips of 0, 50, 150 and 300 ms, for a typist at
# human speed and one twice as fast; today's reading (typed_ahead apply, the learner
# reading every key as a response) beside the new defaults (price, perceived); the page
# before and after the switch turns with the move; and decide_ms at 250, 500 and 1100.
# About 6 minutes on one core. Writes docs/results/timing/*.json and timing.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=docs/results/timing_common.sh
. docs/results/timing_common.sh
run ideal
for speed in 1 2; do
  for rtt in 0 50 150 300; do
    run "today-rtt$rtt-speed$speed" --rtt-ms "$rtt" --speed "$speed" --typed-ahead apply --unseen response
    run "new-rtt$rtt-speed$speed" --rtt-ms "$rtt" --speed "$speed"  --typed-ahead price
  done
done
for speed in 1 2; do
  run "oldpage-today-speed$speed" --rtt-ms 150 --speed "$speed" --switch-after-move --typed-ahead apply --unseen response
  run "oldpage-new-speed$speed" --rtt-ms 150 --speed "$speed" --switch-after-move --typed-ahead price
done
for policy in apply hold; do
  run "policy-$policy" --rtt-ms 150 --typed-ahead "$policy"
done
for dm in 250 500 1100; do
  run "today-decide$dm" --rtt-ms 150 --decide-ms "$dm" --typed-ahead apply --unseen response
  run "new-decide$dm" --rtt-ms 150 --decide-ms "$dm" --typed-ahead price
done
python3 docs/results/timing_table.py "$out" > docs/results/timing.md
echo "wrote $out/*.json and docs/results/timing.md"
