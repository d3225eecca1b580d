"""The training CLI, alone and under torchrun with 2 CPU processes (gloo), including resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from training import checkpoint, loop
from training.configs import CONFIGS

REPO = Path(__file__).resolve().parents[2]


def tiny_config(tmp_path, **changes) -> Path:
    config = {
        "name": "ddp-test", "model_preset": "tiny", "variant": "unconditional",
        "data": {"resolution": 32, "num_workers": 0},  # procedural materials at 32²
        "batch_size": 4, "lr": 1e-3, "warmup_steps": 2, "checkpoint_every": 1, "log_every": 1,
        "device": "cpu", "num_threads": 1, **changes,
    }
    path = tmp_path / "ddp-test.json"
    path.write_text(json.dumps(config))
    return path


def run_cli(args, *, processes=None, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launcher = [sys.executable, "-m", "training.train"] if processes is None else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}",
        "-m", "training.train"]
    result = subprocess.run([*launcher, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return result


def test_list_prints_the_shipped_names():
    names = run_cli(["--list"]).stdout.split()
    assert names == list(CONFIGS)
    assert {"backbone-small", "colocated-small", "natural-small", "flash-no-flash-small", "backbone-paper"} <= set(names)


def test_dry_run_prints_the_resolved_config_with_overrides(tmp_path):
    run_dir = tmp_path / "run"
    out = json.loads(run_cli(["colocated-small", "--dry-run", "--batch-size", "4", "--grad-clip", "none",
                              "--data", "resolution=64", "--run-dir", str(run_dir)]).stdout)
    assert out["name"] == "colocated-small" and out["variant"] == "colocated"
    assert out["batch_size"] == 4 and out["grad_clip"] is None and out["data"]["resolution"] == 64
    assert out["init_from"] == "small-unconditional"
    assert out["run_dir"] == str(run_dir) and not run_dir.exists()  # a dry run writes nothing


def test_torchrun_two_processes_train_checkpoint_and_resume(tmp_path):
    config, run_dir = tiny_config(tmp_path), tmp_path / "run"
    run_cli([str(config), "--max-steps", "2", "--run-dir", str(run_dir), "--no-progress"], processes=2)
    assert [e["step"] for e in loop.read_log(run_dir)] == [1, 2]  # rank 0 alone writes the log
    assert json.loads((run_dir / "run.json").read_text())["world_size"] == 2
    state = checkpoint.load_checkpoint(checkpoint.latest_checkpoint(run_dir))
    assert state["step"] == 2 and state["world_size"] == 2 and state["ema"]["samples_seen"] == 8
    assert [(r["data"]["rank"], r["data"]["step"]) for r in state["ranks"]] == [(0, 2), (1, 2)]
    # the checkpoint holds the unwrapped network's names, not DDP's "module." ones
    assert all(name.startswith("unet.") for name in state["network"])

    run_cli([str(config), "--max-steps", "3", "--run-dir", str(run_dir), "--no-progress"], processes=2)
    assert [e["step"] for e in loop.read_log(run_dir)] == [1, 2, 3]
    resumed = checkpoint.load_checkpoint(checkpoint.latest_checkpoint(run_dir))
    assert resumed["step"] == 3 and [r["data"]["step"] for r in resumed["ranks"]] == [3, 3]
    assert [s for s, _ in checkpoint.list_checkpoints(run_dir)] == [2, 3]

    from matview.diffusion import models

    dest = tmp_path / "model"
    run_cli([str(config), "--run-dir", str(run_dir), "--export", str(dest)])
    exported = models.load(dest)
    assert exported.variant.name == "unconditional" and exported.provenance["steps"] == 3
    assert exported.provenance["samples_seen"] == 12
    assert torch.equal(exported.state_dict()["unet.conv_in.weight"], resumed["ema"]["shadow"]["unet.conv_in.weight"])


def test_sigterm_to_torchrun_checkpoints_the_last_step(tmp_path):
    """torchrun passes SIGTERM to each worker's whole process group, data-loader workers
    included: training must still finish its step and write that step's checkpoint."""
    config = tiny_config(tmp_path, checkpoint_every=1000, data={"resolution": 32, "num_workers": 1})
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
               "-m", "training.train", str(config), "--max-steps", "100000", "--run-dir", str(run_dir), "--no-progress"]
    launcher = subprocess.Popen(command, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (run_dir / loop.LOG_FILE).is_file() or len(loop.read_log(run_dir)) < 3:
            assert launcher.poll() is None and time.monotonic() < deadline, launcher.stdout.read()[-3000:]
            time.sleep(0.2)
        launcher.send_signal(signal.SIGTERM)
        output, _ = launcher.communicate(timeout=120)
    finally:
        launcher.kill()
    logged = loop.read_log(run_dir)[-1]["step"]
    saved = checkpoint.latest_checkpoint(run_dir)
    assert saved is not None, output[-3000:]
    assert checkpoint.load_checkpoint(saved)["step"] == logged >= 3, output[-3000:]


def test_a_niced_process_gives_its_autogroup_its_niceness(tmp_path):
    """torchrun starts each worker in a session (autogroup) of its own, where plain nice
    no longer ranks it below other sessions' jobs: a niced worker shares its niceness."""
    autogroup = tmp_path / "autogroup"
    script = ("from training.distributed import share_niceness_with_autogroup as share; "
              f"print(share({str(autogroup)!r}))")

    def run(*prefix: str) -> str:
        autogroup.write_text("untouched")
        done = subprocess.run([*prefix, sys.executable, "-c", script], capture_output=True, text=True,
                              cwd=REPO, check=True)
        return done.stdout.strip()

    assert run("nice", "-n", "7") == "True"
    assert autogroup.read_text() == str(min(19, os.nice(0) + 7))
    if os.nice(0) == 0:
        assert run() == "False"
        assert autogroup.read_text() == "untouched"
