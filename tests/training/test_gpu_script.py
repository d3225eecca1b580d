"""scripts/gpu_train.sh end to end on the CPU at a tiny size (DRY_RUN=1): train, export,
validate, evaluate both models and compare them, everything under one folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "data" / "materials"


@pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data (training and eval data)")
def test_the_gpu_script_runs_every_step_on_the_cpu(tmp_path):
    out = tmp_path / "gpu-run"
    env = dict(os.environ, DRY_RUN="1", OMP_NUM_THREADS="1", PYTHON=sys.executable)
    done = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_train.sh"), str(out), "5m"], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for name in ("model/config.json", "model/model.safetensors", "validation.json", "validation.md", "curves.png",
                 "eval-embedded.json", "eval-trained.json", "compare.md", "run/validation.jsonl"):
        assert (out / name).is_file(), name
    provenance = json.loads((out / "model" / "config.json").read_text())["provenance"]
    assert provenance["steps"] == 2 and provenance["resolution"] == 128
    curve = [json.loads(line) for line in (out / "run" / "validation.jsonl").read_text().splitlines()]
    assert [entry["step"] for entry in curve] == [0, 1, 2]
    assert "candidate − baseline" in (out / "compare.md").read_text()
