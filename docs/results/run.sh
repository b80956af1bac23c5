#!/usr/bin/env bash
# Reproduces every number and plot in docs/results.md (about 10 minutes on 2 cores).
# Usage: bash docs/results/run.sh   (from the repository root, with assistlab installed)
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results
# The tables of this script are those of issue 12's defaults (the eleven features and
# fight_x_u[u=rotate] at k = 3), named here since issue 29 added fight_x_mode and
# fight_x_dist to the defaults; docs/results/issue29.sh runs the defaults of now.
issue12=rotate,wasted,best_move,repeat,fight,fight_x_good_mode,fight_x_slow,fight_x_confident,fight_x_early,confusion,accept_best,fight_x_u[u=rotate]
common=(--rounds 6 --episodes 40 --trials-per-participant 4 --seed 0 --no-progress)
pops="boltzmann stubborn adaptive confused contextual owner"
oracle() { [ "$1" = owner ] && echo --oracle || true; }
# The eleven features and k = 2 of issue 2: the defaults until issue 12
issue2=(--memory 2 --features rotate,wasted,best_move,repeat,fight,fight_x_good_mode,fight_x_slow,fight_x_confident,fight_x_early,confusion,accept_best)
mkdir -p "$out/issue2"
for map in maze swamps; do
  for pop in $pops; do
    # shellcheck disable=SC2046
    assistlab simulate --population "$pop" --map "$map" "${common[@]}" $(oracle "$pop") \
      --features "$issue12" \
      --json "$out/$pop-$map.json" --plot "$out/$pop-$map.png" > "$out/$pop-$map.txt"
    # shellcheck disable=SC2046
    assistlab simulate --population "$pop" --map "$map" "${common[@]}" $(oracle "$pop") \
      "${issue2[@]}" --json "$out/issue2/$pop-$map.json" > /dev/null
  done
done
# A larger family: every fight_x_effect member (12 more features) on top of the defaults
for map in maze swamps; do
  for pop in adaptive contextual owner; do
    # shellcheck disable=SC2046
    assistlab simulate --population "$pop" --map "$map" "${common[@]}" $(oracle "$pop") \
      --features "$issue12,fight_x_effect" --conditions direct,timeopt,learned \
      --json "$out/family-effect-$pop-$map.json" > "$out/family-effect-$pop-$map.txt"
  done
done
# Which cost-to-go after the rollout serves better (ALGORITHMS.md section 4)?
for pop in boltzmann stubborn contextual; do
  map=maze; [ "$pop" = contextual ] && map=swamps
  assistlab simulate --population "$pop" --map "$map" "${common[@]}" --heuristic soft \
    --features "$issue12" \
    --conditions direct,prior,learned --json "$out/heuristic-soft-$pop-$map.json" \
    > "$out/heuristic-soft-$pop-$map.txt"
done
# Horizon and memory
for h in 1 3; do
  assistlab simulate --population contextual --map swamps "${common[@]}" --horizon "$h" \
    --features "$issue12" \
    --conditions direct,prior,learned --json "$out/horizon-$h-contextual-swamps.json" \
    > "$out/horizon-$h-contextual-swamps.txt"
done
for k in 1 2; do
  for pop in adaptive owner; do
    # shellcheck disable=SC2046
    assistlab simulate --population "$pop" --map maze "${common[@]}" --memory "$k" $(oracle "$pop") \
      --features "$issue12" \
      --conditions direct,timeopt,learned --json "$out/memory-$k-$pop-maze.json" \
      > "$out/memory-$k-$pop-maze.txt"
  done
done
assistlab report $out/{boltzmann,stubborn,adaptive,confused,contextual,owner}-{maze,swamps}.json \
  > "$out/summary.md"
assistlab report $out/issue2/{boltzmann,stubborn,adaptive,confused,contextual,owner}-{maze,swamps}.json \
  > "$out/issue2/summary.md"
assistlab report \
  $out/{adaptive,contextual,owner}-maze.json $out/family-effect-{adaptive,contextual,owner}-maze.json \
  $out/{adaptive,contextual,owner}-swamps.json $out/family-effect-{adaptive,contextual,owner}-swamps.json \
  > "$out/families.md"
assistlab report \
  $out/boltzmann-maze.json $out/heuristic-soft-boltzmann-maze.json \
  $out/stubborn-maze.json $out/heuristic-soft-stubborn-maze.json \
  $out/contextual-swamps.json $out/heuristic-soft-contextual-swamps.json \
  $out/horizon-1-contextual-swamps.json $out/horizon-3-contextual-swamps.json \
  $out/memory-1-adaptive-maze.json $out/memory-2-adaptive-maze.json $out/adaptive-maze.json \
  $out/memory-1-owner-maze.json $out/memory-2-owner-maze.json $out/owner-maze.json \
  > "$out/ablations.md"
# The science tests' size (3 rounds x 20 episodes) over other seeds
for s in 1 2 3 4; do
  for pm in stubborn:maze boltzmann:maze contextual:swamps owner:maze; do
    pop=${pm%%:*}; map=${pm##*:}
    # shellcheck disable=SC2046
    assistlab simulate --population "$pop" --map "$map" --rounds 3 --episodes 20 --seed "$s" \
      --features "$issue12" \
      $(oracle "$pop") --no-progress --json "$out/seed-$s-$pop-$map.json" > /dev/null
  done
done
assistlab report $out/seed-*-stubborn-maze.json $out/seed-*-boltzmann-maze.json \
  $out/seed-*-contextual-swamps.json $out/seed-*-owner-maze.json > "$out/seeds.md"
