#!/usr/bin/env bash
# Set up (scripts/setup.sh), build the datagraph of the bundled sample log, and ask it questions
# with the offline builtin analyst: no server, no API key, nothing leaves the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
DG=.venv/bin/datagraph
OUT=${OUT:-out}
mkdir -p "$OUT"
$DG build sample_logs/building.mcap -o "$OUT/building.datagraph" --force
$DG info "$OUT/building.datagraph"
$DG query-near "$OUT/building.datagraph" "is there a person lying on the floor?" --node 0 --stop-on-found
$DG query-path "$OUT/building.datagraph" "is the corridor blocked?" --from 0 --to "$($DG info "$OUT/building.datagraph" --json | .venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["nodes"]-1)')"
$DG render "$OUT/building.datagraph" -o "$OUT/map.png"
echo "demo: map written to $OUT/map.png" >&2
