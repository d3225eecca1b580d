#!/usr/bin/env bash
# Set up (idempotent) and run the main job: capture the bundled demo photo with the embedded
# default colocated model, 10 seeded replicates ranked by render error, into out/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/matview capture matview/samples/flash.png --variant colocated --num-seeds 10 -o out/demo "$@"
echo "demo: replicates and ranking.json in out/demo"
