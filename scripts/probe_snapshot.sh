#!/usr/bin/env bash
# Probe an unfinished training run: export its current EMA as a snapshot, then measure how often its plans
# pass through walls (client.wallcheck) and, with EPISODES > 0, a short episode run per mode.
#   scripts/probe_snapshot.sh configs/pointmaze-giant-stitch-v2.toml training-state/pointmaze-giant-stitch-v2 gsc parallel
# Writes results/<name>/snapshots/<version>-step<N>/.
set -euo pipefail
cd "$(dirname "$0")/.."
config=$1
run_dir=$2
shift 2
modes=("$@")
py=${PYTHON:-.venv/bin/python}
name=$($py -c "import sys; from compdiffuser.config import load_config; print(load_config(sys.argv[1]).name)" "$config")
version=$($py -c "import sys; from compdiffuser.config import load_config; print(load_config(sys.argv[1]).version)" "$config")
step=$($py -c "import json, sys; from safetensors import safe_open
with safe_open(sys.argv[1], framework='pt') as f: print(json.loads(f.metadata()['trainer'])['planner_step'])" \
  "$run_dir/state.safetensors")
snapshot=$version-step$step
out=results/$name/snapshots/$snapshot
mkdir -p "$out"
$py -m compdiffuser.train --config "$config" --run-dir "$run_dir" --snapshot "$snapshot" --models-dir out/snapshots
model=out/snapshots/$name/$snapshot
env=$($py -c "import json, sys; print(json.load(open(sys.argv[1]))['data'].get('env', 'pointmaze'))" "$model/manifest.json")
if [ "$env" = pointmaze ]; then  # the wall probe is a maze's; other envs go straight to episodes
  $py -m client.wallcheck --model "$model" --modes "${modes[@]}" --cell-distances ${CELLS:-6:3 10:4 14:6} \
    --tasks --problems "${PROBLEMS:-30}" --json "$out/wallcheck.json"
fi
if [ "${EPISODES:-0}" -gt 0 ]; then
  for mode in "${modes[@]}"; do
    $py -m client.evaluate --model "$model" --episodes-per-task "$EPISODES" --seeds 0 --mode "$mode" \
      --json "$out/$mode.json" --figures "$out/figures-$mode" --no-progress
  done
fi
