# Sourced by docs/results/timing.sh and predict.sh: the runs they share.
# The learned model's features of issue 12, as docs/results/run.sh's tables (issue 29
# added fight_x_mode and fight_x_dist to the defaults after these runs)
out=docs/results/timing
mkdir -p "$out"
issue12=rotate,wasted,best_move,repeat,fight,fight_x_good_mode,fight_x_slow,fight_x_confident,fight_x_early,confusion,accept_best,fight_x_u[u=rotate]
base=(--population boltzmann --map maze --rounds 5 --episodes 40 --seed 11 --no-progress --features "$issue12")
run() {
  local name=$1
  shift
  assistlab simulate "${base[@]}" "$@" --json "$out/$name.json" > /dev/null
}
