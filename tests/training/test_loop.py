"""The training loop: exact resume, checkpoint rotation, lr warm-up, EMA arithmetic, export."""

from __future__ import annotations

import json
import math
import os
import signal

import pytest
import torch

from matview.diffusion.denoiser import v_loss
from matview.diffusion.models import build
from training import checkpoint, loop
from training.ema import EMA
from training.lr import learning_rate


# --- lr -----------------------------------------------------------------------------------


def test_learning_rate_warms_up_linearly_then_stays():
    lrs = [learning_rate(s, base_lr=1e-3, warmup_steps=4) for s in range(8)]
    assert lrs[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3])
    assert lrs[4:] == [1e-3] * 4
    assert learning_rate(0, base_lr=1e-3, warmup_steps=0) == 1e-3
    with pytest.raises(ValueError, match="step"):
        learning_rate(-1, base_lr=1e-3, warmup_steps=4)


# --- EMA ----------------------------------------------------------------------------------


def test_ema_halves_an_old_weight_after_one_half_life():
    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    ema = EMA(net, half_life_samples=8, rampup=None)
    with torch.no_grad():
        net.weight.fill_(1.0)
    ema.update(net, batch_size=8)  # one half-life: 0.5 * 0 + 0.5 * 1
    assert ema.shadow["weight"].item() == pytest.approx(0.5)
    for _ in range(4):
        ema.update(net, batch_size=2)  # another half-life in four steps
    assert ema.shadow["weight"].item() == pytest.approx(0.75)
    assert ema.samples_seen == 16


def test_ema_rampup_caps_the_half_life_early_on():
    net = torch.nn.Linear(1, 1, bias=False)
    ema = EMA(net, half_life_samples=1e6, rampup=0.5)
    # first step of 4 samples: half-life min(1e6, 0.5 * 4) = 2 samples -> beta = 0.5 ** 2
    assert ema.decay(4) == pytest.approx(0.25)


def test_ema_state_round_trip_and_copy_to():
    net = torch.nn.Linear(3, 2)
    ema = EMA(net, half_life_samples=10)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    ema.update(net, batch_size=5)
    other = EMA(torch.nn.Linear(3, 2), half_life_samples=99)
    other.load_state_dict(ema.state_dict())
    target = torch.nn.Linear(3, 2)
    other.copy_to(target)
    assert torch.equal(target.weight, ema.shadow["weight"])
    assert other.samples_seen == 5 and other.half_life_samples == 10
    with pytest.raises(ValueError, match="does not match"):
        EMA(torch.nn.Linear(3, 2, bias=False), half_life_samples=1).load_state_dict(ema.state_dict())


# --- the loop: the real tiny network and v-loss, on a local stand-in for the data pipeline ----


class TinyBatches:
    """Batches that are a function of (seed, step, rank), with the pipeline's state protocol."""

    def __init__(self, *, batch_size, seed, rank, world_size, size=16):
        self.batch_size, self.seed, self.rank, self.size = batch_size, seed, rank, size
        self.step = 0

    def __iter__(self):
        return self

    def __next__(self):
        g = torch.Generator().manual_seed(self.seed * 7919 + self.step * 31 + self.rank)
        self.step += 1
        return {"x0": torch.rand(self.batch_size, 10, self.size, self.size, generator=g) * 2 - 1, "cond": None}

    def state_dict(self):
        return {"step": self.step}

    def load_state_dict(self, state):
        self.step = state["step"]


def run(run_dir, max_steps, **overrides):
    kwargs = dict(
        run_dir=run_dir, data=TinyBatches, max_steps=max_steps, model_preset="tiny", batch_size=4,
        lr=1e-2, warmup_steps=2, weight_decay=0.01, ema_half_life_samples=8, grad_clip=0.5,
        checkpoint_every=2, log_every=1, seed=3, device="cpu", progress=False, command=["test"],
    )
    kwargs.update(overrides)
    return loop.training_loop(**kwargs)


def final_state(run_dir):
    return checkpoint.load_checkpoint(checkpoint.latest_checkpoint(run_dir))


def assert_bit_equal(a, b, where="state"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_bit_equal(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_bit_equal(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_six_steps_equal_three_plus_three_resumed(tmp_path, capsys):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    run(straight, 6)
    first = run(resumed, 3, checkpoint_every=100)  # only the final checkpoint, at step 3
    assert first["step"] == 3 and checkpoint.list_checkpoints(resumed)[-1][0] == 3
    assert "resuming" not in capsys.readouterr().out
    out = run(resumed, 6)
    assert out == {"step": 6, "samples_seen": 24, "run_dir": str(resumed)}
    assert "resuming from checkpoint checkpoint-00000003.safetensors (step 3)" in capsys.readouterr().out
    a, b = final_state(straight), final_state(resumed)
    assert a["step"] == b["step"] == 6
    for part in ("network", "ema", "optimizer"):
        assert_bit_equal(a[part], b[part], part)
    assert_bit_equal(a["ranks"][0]["data"], b["ranks"][0]["data"], "data")
    # training changed the weights, and the EMA lags behind them
    key = "unet.conv_in.weight"
    torch.manual_seed(3)
    assert not torch.equal(a["network"][key], build("tiny").state_dict()[key])
    assert not torch.equal(a["ema"]["shadow"][key], a["network"][key])
    # the resumed log has each step once, with the same losses as the straight run
    log_a, log_b = loop.read_log(straight), loop.read_log(resumed)
    assert [e["step"] for e in log_b] == [1, 2, 3, 4, 5, 6]
    assert [e["loss"] for e in log_a] == [e["loss"] for e in log_b]
    assert [e["lr"] for e in log_a] == pytest.approx([5e-3, 1e-2, 1e-2, 1e-2, 1e-2, 1e-2])


def test_rerun_of_a_finished_run_does_nothing_and_keeps_two_checkpoints(tmp_path):
    run(tmp_path, 6)
    assert [s for s, _ in checkpoint.list_checkpoints(tmp_path)] == [4, 6]
    before = final_state(tmp_path)
    assert run(tmp_path, 6)["step"] == 6
    assert_bit_equal(before["network"], final_state(tmp_path)["network"])
    assert not list(tmp_path.glob(".tmp-*"))
    record = json.loads((tmp_path / "run.json").read_text())
    assert record["model_preset"] == "tiny" and record["command"] == ["test"]


def test_resume_log_drops_lines_past_the_checkpoint(tmp_path):
    run(tmp_path, 3, checkpoint_every=100)
    with open(tmp_path / "log.jsonl", "a") as f:  # a crash after logging step 4 but before its checkpoint
        f.write(json.dumps({"step": 4, "loss": 9.0}) + "\n")
    run(tmp_path, 5, checkpoint_every=100)
    assert [e["step"] for e in loop.read_log(tmp_path)] == [1, 2, 3, 4, 5]
    assert loop.read_log(tmp_path)[3]["loss"] != 9.0


def test_resume_refuses_other_settings(tmp_path):
    run(tmp_path, 2)
    with pytest.raises(ValueError, match="batch_size=4"):
        run(tmp_path, 4, batch_size=8)


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(ValueError, match="precision"):
        run(tmp_path, 2, precision="fp16")
    with pytest.raises(ValueError, match="batch_size"):
        run(tmp_path, 2, batch_size=0)


class ConditionedBatches(TinyBatches):
    """TinyBatches with a colocated-shaped condition (photo + halfway map, 6 channels)."""

    def __next__(self):
        batch = super().__next__()
        return {**batch, "cond": batch["x0"][:, :6].flip(-1)}


class OneMaterial(TinyBatches):
    """Every sample is the same smooth pattern: a denoiser can learn it, so the loss must fall."""

    def __next__(self):
        self.step += 1
        ramp = torch.linspace(-0.8, 0.8, self.size)
        x0 = (ramp[None, :, None] * ramp[None, None, :] * torch.linspace(-1, 1, 10)[:, None, None])
        return {"x0": x0.expand(self.batch_size, -1, -1, -1).clone(), "cond": None}


def test_training_lowers_the_loss_when_there_is_something_to_learn(tmp_path):
    run(tmp_path, 40, data=OneMaterial, lr=3e-3, warmup_steps=5, batch_size=8, checkpoint_every=40)
    assert all(math.isfinite(e["loss"]) for e in loop.read_log(tmp_path))
    torch.manual_seed(3)
    initial = build("tiny")  # the run's own initialisation (seed 3)
    trained = build("tiny")
    trained.load_state_dict(final_state(tmp_path)["network"])
    x0 = next(OneMaterial(batch_size=32, seed=0, rank=0, world_size=1))["x0"]
    t = torch.linspace(0, 999, 32).long()
    noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        before, after = (v_loss(m, x0, None, t, noise).item() for m in (initial, trained))
    assert after < 0.75 * before


def test_checkpoint_round_trips_nested_state(tmp_path):
    import numpy as np

    state = {
        "optimizer": {"state": {0: {"step": torch.tensor(3.0)}}, "param_groups": [{"betas": (0.9, 0.99)}]},
        "numpy": np.random.get_state(),
        "python": __import__("random").getstate(),
        "torch": torch.get_rng_state(),
    }
    back = checkpoint.load_checkpoint(checkpoint.save_checkpoint(state, tmp_path, 7))
    assert back["optimizer"]["state"][0]["step"].item() == 3.0
    assert back["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.99)
    assert back["python"] == state["python"]
    assert back["numpy"][1].dtype == np.uint32 and (back["numpy"][1] == state["numpy"][1]).all()
    (tmp_path / "checkpoint-00000009.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint-00000009"):
        checkpoint.load_checkpoint(tmp_path / "checkpoint-00000009.safetensors")


def test_export_ema_writes_a_loadable_matview_checkpoint(tmp_path):
    from matview.diffusion import models

    run(tmp_path / "run", 4)
    dest = loop.export_ema(tmp_path / "run", tmp_path / "model", command=["export", "test"])
    model = models.load(dest)
    state = final_state(tmp_path / "run")
    for name, value in model.state_dict().items():
        assert torch.equal(value, state["ema"]["shadow"][name]), name
    provenance = model.provenance
    assert provenance["steps"] == 4 and provenance["samples_seen"] == 16
    assert provenance["run"]["command"] == ["test"] and provenance["export_command"] == ["export", "test"]
    run(tmp_path / "run", 6)
    loop.export_ema(tmp_path / "run", dest, dtype=torch.float16)  # replaces the export in place
    half = models.load(dest)
    assert half.provenance["steps"] == 6 and half.provenance["export_dtype"] == "float16"
    shadow = final_state(tmp_path / "run")["ema"]["shadow"]
    for name, value in half.state_dict().items():
        assert value.dtype == torch.float32 and torch.equal(value, shadow[name].half().float()), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model", "run"]


def test_finetune_starts_from_the_backbone_widened(tmp_path):
    run(tmp_path / "backbone", 2)
    backbone_ema = final_state(tmp_path / "backbone")["ema"]["shadow"]
    widened = []
    real_initial = loop._initial_model

    def spy(*args):
        widened.append(real_initial(*args))
        return widened[-1]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(loop, "_initial_model", spy)
        run(tmp_path / "colocated", 1, variant="colocated", init_from=str(tmp_path / "backbone"),
            data=ConditionedBatches, lr=0.0)
    start = widened[0].state_dict()
    key = "unet.conv_in.weight"
    assert start[key].shape[1] == 16
    assert torch.equal(start[key][:, :10], backbone_ema[key]) and not start[key][:, 10:].any()
    assert torch.equal(start["unet.conv_out.weight"], backbone_ema["unet.conv_out.weight"])


class SignalledBatches(TinyBatches):
    """Sends this process SIGTERM while making the batch of step 2 (the third)."""

    def __next__(self):
        if self.step == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return super().__next__()


def test_sigterm_finishes_the_step_checkpoints_and_a_rerun_continues(tmp_path):
    out = run(tmp_path / "stopped", 6, data=SignalledBatches, checkpoint_every=100)
    assert out["step"] == 3 and checkpoint.list_checkpoints(tmp_path / "stopped")[-1][0] == 3
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the loop's handler is gone again
    run(tmp_path / "stopped", 6, checkpoint_every=100)
    run(tmp_path / "straight", 6, checkpoint_every=100)
    assert_bit_equal(final_state(tmp_path / "stopped")["network"], final_state(tmp_path / "straight")["network"])


def test_resume_and_export_rebuild_the_recorded_network_when_the_preset_changes(tmp_path, monkeypatch):
    from matview.diffusion import models
    from matview.diffusion import network

    run(tmp_path / "run", 2, unet_overrides={"widths": [16, 32, 32, 64]})
    recorded = json.loads((tmp_path / "run" / "run.json").read_text())["unet"]
    assert recorded["widths"] == [16, 32, 32, 64]
    monkeypatch.setitem(network.PRESETS, "tiny", network.PRESETS["tiny"].replace(widths=(8, 16, 16, 16)))
    assert run(tmp_path / "run", 3, unet_overrides={"widths": [16, 32, 32, 64]})["step"] == 3
    exported = models.load(loop.export_ema(tmp_path / "run", tmp_path / "model"))
    assert list(exported.unet.config.widths) == [16, 32, 32, 64]


def test_training_config_is_the_one_home_of_the_settings():
    """training_loop declares no setting of its own: each is a TrainingConfig field with its default there."""
    import dataclasses
    import inspect

    from training.configs import TrainingConfig

    fields = {field.name for field in dataclasses.fields(TrainingConfig)}
    parameters = inspect.signature(loop.training_loop).parameters
    assert not fields & set(parameters), "a training setting is declared twice"
    assert {"config", "progress", "command"} <= set(parameters)


def test_precision_auto_is_bf16_on_gpus_and_native_bf16_cpus_only(monkeypatch):
    monkeypatch.setattr(loop, "cpu_has_bf16", lambda: False)
    assert loop.resolve_precision("auto", torch.device("cpu")) == "fp32"
    assert loop.resolve_precision("auto", torch.device("cuda")) == "bf16"
    monkeypatch.setattr(loop, "cpu_has_bf16", lambda: True)
    assert loop.resolve_precision("auto", torch.device("cpu")) == "bf16"
    assert loop.resolve_precision("fp32", torch.device("cpu")) == "fp32"


def test_a_bf16_run_trains_and_resumes_exactly(tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    run(straight, 4, precision="bf16")
    run(resumed, 2, precision="bf16")
    run(resumed, 4, precision="bf16")
    a, b = final_state(straight), final_state(resumed)
    assert_bit_equal(a["network"], b["network"], "network")
    assert all(math.isfinite(entry["loss"]) for entry in loop.read_log(straight))
