#!/usr/bin/env bash
# Reproduces every number and plot in docs/results.md (about 3 minutes on 2 cores).
# Usage: bash docs/results/run.sh   (from the repository root, with assistlab installed)
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results
common=(--rounds 6 --episodes 40 --trials-per-participant 4 --seed 0 --no-progress)
for map in maze swamps; do
  for pop in boltzmann stubborn adaptive confused contextual; do
    assistlab simulate --population "$pop" --map "$map" "${common[@]}" \
      --json "$out/$pop-$map.json" --plot "$out/$pop-$map.png" > "$out/$pop-$map.txt"
  done
done
# Which cost-to-go after the rollout serves better (ALGORITHMS.md section 4)?
for pop in boltzmann stubborn contextual; do
  map=maze; [ "$pop" = contextual ] && map=swamps
  assistlab simulate --population "$pop" --map "$map" "${common[@]}" --heuristic soft \
    --conditions direct,prior,learned --json "$out/heuristic-soft-$pop-$map.json" \
    > "$out/heuristic-soft-$pop-$map.txt"
done
# Horizon and memory
for h in 1 3; do
  assistlab simulate --population contextual --map swamps "${common[@]}" --horizon "$h" \
    --conditions direct,prior,learned --json "$out/horizon-$h-contextual-swamps.json" \
    > "$out/horizon-$h-contextual-swamps.txt"
done
for k in 1 3; do
  assistlab simulate --population adaptive --map maze "${common[@]}" --memory "$k" \
    --conditions direct,learned --json "$out/memory-$k-adaptive-maze.json" \
    > "$out/memory-$k-adaptive-maze.txt"
done
assistlab report $out/{boltzmann,stubborn,adaptive,confused,contextual}-{maze,swamps}.json \
  > "$out/summary.md"
assistlab report \
  $out/boltzmann-maze.json $out/heuristic-soft-boltzmann-maze.json \
  $out/stubborn-maze.json $out/heuristic-soft-stubborn-maze.json \
  $out/contextual-swamps.json $out/heuristic-soft-contextual-swamps.json \
  $out/horizon-1-contextual-swamps.json $out/horizon-3-contextual-swamps.json \
  $out/memory-1-adaptive-maze.json $out/adaptive-maze.json $out/memory-3-adaptive-maze.json \
  > "$out/ablations.md"
# The science tests' size (3 rounds x 20 episodes) over other seeds
for s in 1 2 3 4; do
  for pm in stubborn:maze boltzmann:maze contextual:swamps; do
    pop=${pm%%:*}; map=${pm##*:}
    assistlab simulate --population "$pop" --map "$map" --rounds 3 --episodes 20 --seed "$s" \
      --no-progress --json "$out/seed-$s-$pop-$map.json" > /dev/null
  done
done
assistlab report $out/seed-*-stubborn-maze.json $out/seed-*-boltzmann-maze.json \
  $out/seed-*-contextual-swamps.json > "$out/seeds.md"
