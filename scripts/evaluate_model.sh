#!/usr/bin/env bash
# Evaluate one shipped model in every mode the comparison table needs, 5 tasks x 20 episodes x 3 seeds each,
# writing results/<name>/<mode>.json and one figure per task, then the model card (WITH_ACTIONS=1 adds the
# inverse-dynamics control run).
#   scripts/evaluate_model.sh pointmaze-medium-stitch
set -euo pipefail
cd "$(dirname "$0")/.."
name=$1
shift
py=${PYTHON:-.venv/bin/python}
out=results/$name
mkdir -p "$out"
for mode in autoregressive parallel gsc; do
  $py -m client.evaluate --model "models/$name" --episodes-per-task 20 --seeds 0 1 2 --mode $mode \
    --json "$out/$mode.json" --figures "$out/figures-$mode" --no-progress "$@"
done
if [ "${WITH_ACTIONS:-0}" = 1 ]; then  # the inverse-dynamics control path, open loop between frames
  $py -m client.evaluate --model "models/$name" --episodes-per-task 20 --seeds 0 1 2 --mode autoregressive \
    --control actions --json "$out/autoregressive-actions.json" --no-progress "$@"
fi
version=$(ls "models/$name" | sort -V | tail -n 1)
$py -m client.card "models/$name/$version" "$out"/*.json
