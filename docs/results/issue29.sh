#!/usr/bin/env bash
# Reproduces the issue 29 tables of docs/results.md: every population on the two bundled
# maps and on a map of our own never tuned on (docs/results/maps/orchard.txt), with the
# defaults before and after issue 29, and exploration with a price. About 15 minutes on
# 2 cores. Usage: bash docs/results/issue29.sh (from the repository root)
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/issue29
mkdir -p "$out/before" "$out/explore" "$out/switches" "$out/small"
common="--rounds 5 --episodes 40 --trials-per-participant 4 --seed 0 --no-progress"
pops="boltzmann stubborn adaptive confused contextual owner modal weary homing"
maps="maze swamps docs/results/maps/orchard.txt"
# The defaults of issue 12 (the eleven features and fight_x_u[u=rotate] at k = 3)
before="--features rotate,wasted,best_move,repeat,fight,fight_x_good_mode,fight_x_slow,fight_x_confident,fight_x_early,confusion,accept_best,fight_x_u[u=rotate]"
jobs_file=$(mktemp)
for map in $maps; do
  m=$(basename "$map" .txt)
  for pop in $pops; do
    o=--oracle; [ "$pop" = boltzmann ] && o=
    echo "assistlab simulate --population $pop --map $map $common $o --json $out/$pop-$m.json" >> "$jobs_file"
    echo "assistlab simulate --population $pop --map $map $common $o $before --json $out/before/$pop-$m.json" >> "$jobs_file"
  done
done
# Trial memory: the defaults and every fight_x_switches member (not a default, results.md)
for map in $maps; do
  m=$(basename "$map" .txt)
  for pop in weary owner modal; do
    echo "assistlab simulate --population $pop --map $map $common --oracle --features default,fight_x_switches --json $out/switches/$pop-$m.json" >> "$jobs_file"
  done
done
# Why fight_x_switches is no default: the science tests' size (3 rounds of 20, one trial each)
for pop in owner modal weary homing; do
  for f in default default,fight_x_switches; do
    echo "assistlab simulate --population $pop --map maze --rounds 3 --episodes 20 --seed 0 --no-progress --oracle --features $f --json $out/small/$pop-${f//,/+}.json" >> "$jobs_file"
  done
done
# Exploration with a price: users whose fights no feature predicts (stubborn, rho = 0.5),
# and the populations of issue 29, with a budget of 6 cost units (two switches) an episode
for map in maze swamps; do
  for pop in stubborn modal weary homing; do
    p=; [ "$pop" = stubborn ] && p="--user-param rho=0.5"
    o=--oracle; [ "$pop" = stubborn ] && o=
    echo "assistlab simulate --population $pop $p --map $map $common $o --json $out/explore/$pop-$map-off.json" >> "$jobs_file"
    echo "assistlab simulate --population $pop $p --map $map $common $o --explore 6 --json $out/explore/$pop-$map-6.json" >> "$jobs_file"
  done
done
xargs -P 2 -I CMD sh -c 'CMD > /dev/null' < "$jobs_file"
rm -f "$jobs_file"
for dir in "$out" "$out/before"; do
  files=""
  for m in maze swamps orchard; do
    for pop in $pops; do files="$files $dir/$pop-$m.json"; done
  done
  # shellcheck disable=SC2086
  assistlab report $files | sed -n '1,/^$/p' > "$dir/summary.md"
done
# shellcheck disable=SC2046
assistlab report $(ls $out/small/*.json) | sed -n '1,/^$/p' > "$out/small/summary.md"
# shellcheck disable=SC2046
assistlab report $(ls $out/switches/*.json) | sed -n '1,/^$/p' > "$out/switches/summary.md"
# shellcheck disable=SC2046
assistlab report $(ls $out/explore/*.json) | sed -n '1,/^$/p' > "$out/explore/summary.md"
