#!/usr/bin/env bash
# Evaluate one trained model in every mode of plain composition (--route off; the route rows come from
# scripts/evaluate_routes.sh) the comparison table needs, 5 tasks x 20 episodes x 3 seeds each,
# writing results/<name>/<mode>.json and one figure per task, then the model card (WITH_ACTIONS=1 adds the
# inverse-dynamics control run). Chunk models run autoregressive, parallel and gsc; a monolithic baseline
# (Decision Diffuser) runs its one mode. MODELS_DIR picks the repository (default models; baselines/ holds
# the Decision-Diffuser baselines).
#   scripts/evaluate_model.sh pointmaze-medium-stitch
#   MODELS_DIR=baselines scripts/evaluate_model.sh pointmaze-medium-stitch-dd
set -euo pipefail
cd "$(dirname "$0")/.."
name=$1
shift
py=${PYTHON:-.venv/bin/python}
repo=${MODELS_DIR:-models}
out=results/$name
version=$(ls "$repo/$name" | sort -V | tail -n 1)
architecture=$($py -c "import json, sys; print(json.load(open(sys.argv[1])).get('architecture', 'chunk'))" \
  "$repo/$name/$version/manifest.json")
if [ "$architecture" = monolithic ]; then modes=monolithic; else modes="autoregressive parallel gsc"; fi
mkdir -p "$out"
for mode in $modes; do
  $py -m client.evaluate --model "$repo/$name" --episodes-per-task 20 --seeds 0 1 2 --mode "$mode" --route off \
    --json "$out/$mode.json" --figures "$out/figures-$mode" --no-progress "$@"
done
if [ "${WITH_ACTIONS:-0}" = 1 ]; then  # the inverse-dynamics control path, open loop between frames
  first=${modes%% *}
  $py -m client.evaluate --model "$repo/$name" --episodes-per-task 20 --seeds 0 1 2 --mode "$first" --route off \
    --control actions --json "$out/$first-actions.json" --no-progress "$@"
fi
$py -m client.card "$repo/$name/$version" "$out"/*.json
