#!/usr/bin/env bash
# Start or resume a training run in the background-friendly way this project trains on CPUs:
# 2 DDP processes x 1 thread at the lowest priority, for a time box, then export its EMA.
#   scripts/train.sh CONFIG [TIME_BOX]       e.g. scripts/train.sh colocated-small-128 90m
# CONFIG: a shipped config (python -m training.train --list). The run folder is runs/CONFIG
# (RUN_DIR overrides); rerunning the same command resumes it. A v2 run folder without a
# checkpoint starts from the embedded v2-VARIANT weights when they exist (a fresh clone
# continues the shipped model). The export goes to out/CONFIG; copy it to
# matview/diffusion/models/embedded/NAME to ship it.
set -euo pipefail
cd "$(dirname "$0")/.."
config=${1:?usage: scripts/train.sh CONFIG [TIME_BOX]}
box=${2:-60m}
run=${RUN_DIR:-runs/$config}
init=()
if [[ "$config" == *-v2 ]]; then
  shipped="v2-${config%-v2}"
  if ! ls "$run"/checkpoint-*.safetensors >/dev/null 2>&1 && [ -d "matview/diffusion/models/embedded/$shipped" ]; then
    init=(--init-from "$shipped")
    echo "train: $run has no checkpoint; starting from the embedded $shipped weights"
  fi
fi
export OMP_NUM_THREADS=1
# With autogroup scheduling (Linux's default for desktops and many servers) nice only ranks
# processes within one session, and torchrun starts each worker in a session of its own: the
# workers give their autogroup their niceness (training.distributed.share_niceness_with_autogroup),
# else they take half the CPU from whatever else the machine runs (measured: 40 % per process
# at nice 19 against 7 % for a nice-10 eval in another session).
low_priority() { nice -n 19 "$@"; }
status=0
low_priority timeout --foreground -s TERM "$box" \
  .venv/bin/torchrun --nproc-per-node 2 -m training.train "$config" --run-dir "$run" --no-progress "${init[@]}" || status=$?
# 124: the time box ended the run (it checkpointed its last step); anything else is a failure
if [ "$status" -ne 0 ] && [ "$status" -ne 124 ]; then
  echo "train: training failed (exit $status); nothing exported" >&2
  exit "$status"
fi
.venv/bin/python -m training.train "$config" --run-dir "$run" --export "out/$config" \
  --export-dtype float16 --export-resolution 128
echo "train: exported $run to out/$config"
