#!/usr/bin/env bash
# Start or resume a model v2 training run in the background-friendly way this project trains on
# CPUs: 2 DDP processes x 1 thread at nice 19, for a time box, then export its EMA.
#   scripts/train-v2.sh [VARIANT] [TIME_BOX]       e.g. scripts/train-v2.sh colocated 90m
# VARIANT: colocated (default) | natural | flash-no-flash. The run folder is runs/VARIANT-v2
# (RUN_DIR overrides). A run folder without a checkpoint starts from the embedded
# v2-VARIANT weights when they exist (a fresh clone continues the shipped model), else from
# scratch. Rerunning the same command resumes. The export goes to out/v2-VARIANT; copy it to
# matview/models/embedded/v2-VARIANT to ship it.
set -euo pipefail
cd "$(dirname "$0")/.."
variant=${1:-colocated}
box=${2:-60m}
run=${RUN_DIR:-runs/$variant-v2}
config="$variant-v2"
init=()
if ! ls "$run"/checkpoint-*.safetensors >/dev/null 2>&1 && [ -d "matview/models/embedded/v2-$variant" ]; then
  init=(--init-from "v2-$variant")
  echo "train-v2: $run has no checkpoint; starting from the embedded v2-$variant weights"
fi
export OMP_NUM_THREADS=1
# With autogroup scheduling (Linux's default for desktops and many servers) nice only ranks
# processes within one session: the run gets a session of its own whose autogroup is niced
# to 19, else it takes half the CPU from whatever else the machine runs (measured: 40 % per
# process at nice 19 against 7 % for a nice-10 eval in another session).
low_priority() {
  setsid -w bash -c 'echo 19 > /proc/self/autogroup 2>/dev/null; exec nice -n 19 "$@"' low_priority "$@"
}
status=0
low_priority timeout --foreground -s TERM "$box" \
  .venv/bin/torchrun --nproc-per-node 2 -m training.train "$config" --run-dir "$run" --no-progress "${init[@]}" || status=$?
# 124: the time box ended the run (it checkpointed its last step); anything else is a failure
if [ "$status" -ne 0 ] && [ "$status" -ne 124 ]; then
  echo "train-v2: training failed (exit $status); nothing exported" >&2
  exit "$status"
fi
.venv/bin/python -m training.train "$config" --run-dir "$run" --export "out/v2-$variant" \
  --export-dtype float16 --export-resolution 128
echo "train-v2: exported $run to out/v2-$variant"
