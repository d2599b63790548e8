#!/usr/bin/env bash
# Evaluate a model with a route graph the way the README's route table needs it: the graph's route alone
# (direct) and the route with composed segments, each with the waypoint controller and with the inverse-
# dynamics actions, 5 tasks x 20 episodes x seeds 0 1 2, reports in results/<name>/routes/<label>.json.
# Extra arguments go to every run (e.g. --num-candidates 5 --denoise-steps 10).
#   scripts/evaluate_routes.sh pointmaze-giant-stitch [models/pointmaze-giant-stitch/v1] [LABEL-SUFFIX]
set -euo pipefail
cd "$(dirname "$0")/.."
name=$1
model=${2:-models/$name}
suffix=${3:-}
shift $(( $# < 3 ? $# : 3 ))
py=${PYTHON:-.venv/bin/python}
out=results/$name/routes
mkdir -p "$out"
for route in direct segments; do
  for control in waypoints actions; do
    label=$route$suffix-$control
    [ -f "$out/$label.json" ] && continue  # resumable: finished runs are kept
    $py -m client.evaluate --model "$model" --episodes-per-task 20 --seeds 0 1 2 --route "$route" \
      --control "$control" --json "$out/$label.json" --figures "$out/figures-$label" --no-progress "$@"
  done
done
