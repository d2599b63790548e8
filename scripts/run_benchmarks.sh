#!/usr/bin/env bash
# Run the serving benchmarks on the shipped models, one after another (never beside another busy job: this
# machine has 2 cores), keeping each one's printed table and JSON in results/bench/ for docs/BENCHMARKS.md.
#   scripts/run_benchmarks.sh            # plan_latency, forward_backends, denoiser_parts, service_overhead, throughput
#   scripts/run_benchmarks.sh throughput # just one
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-.venv/bin/python}
out=results/bench
mkdir -p "$out"
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(plan_latency forward_backends denoiser_parts service_overhead throughput)
for name in "${names[@]}"; do
  echo "== python -m bench.$name --json $out/$name.json ($(date -u +%FT%TZ), $(git describe --always --dirty))" \
    | tee "$out/$name.txt"
  $py -m bench."$name" --json "$out/$name.json" 2>&1 | tee -a "$out/$name.txt"
done
