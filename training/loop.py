"""The training loop: one function, its keyword arguments documented (STYLE items 8-10).

`training_loop(config)` trains a matview model with AdamW, a linear warm-up, an EMA of the
weights and gradient clipping, on one process or under torchrun (DDP); its settings, their
defaults and their meaning are the fields of `training.configs.TrainingConfig`, declared once
(EDM2-style keyword overrides: `training_loop(config, lr=...)`, or `training_loop(run_dir=...,
data=..., max_steps=...)` on the defaults). It checkpoints into the run folder; running the
same call again finds the newest checkpoint and
continues exactly where it stopped, on the same data order. `export_ema(run_dir, dest)`
turns a run's EMA weights into a matview checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import random
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from matview.core import variants
from matview.core.io import write_text_atomic
from matview.core.variants import Variant
from matview.diffusion.network import keep_large_allocations

from training import checkpoint, distributed
from training.configs import TrainingConfig
from training.ema import EMA
from training.losses import TrainingLoss
from training.lr import learning_rate

RUN_FILE = "run.json"
LOG_FILE = "log.jsonl"
VALIDATION_FILE = "validation.jsonl"
PRECISIONS = ("fp32", "bf16", "auto")

#: data(batch_size=, seed=, rank=, world_size=) -> an iterator of {"x0": (B,10,H,W), "cond": (B,k,H,W)|None}
#: with state_dict()/load_state_dict(); a dict means keyword arguments for training.pipeline.TrainingBatches
#: (or for the class its "class_name" names).
DataSpec = dict | Callable[..., Iterator[dict]]


def training_loop(config: TrainingConfig | None = None, /, *, progress: bool = True,
                  command: list[str] | None = None, **fields: Any) -> dict:
    """Train (or keep training) the run of `config` up to its `max_steps` optimiser steps.

    config: a `training.configs.TrainingConfig`, where every setting, its default and its
        meaning are declared once; keyword `fields` replace its fields. Without a config they
        fill a fresh one named after the run folder: `training_loop(run_dir=..., data=...,
        max_steps=...)`.
    progress: show a tqdm bar (main process only).
    command: recorded with the config in run.json and in exported provenance (default sys.argv).

    Returns: {"step", "samples_seen", "run_dir"} at the end.
    """
    # run.json (and so an export's provenance) records a given config; keyword-only calls record none
    recorded = None
    if config is None:
        fields.setdefault("name", Path(fields.get("run_dir") or "run").name)
        config = TrainingConfig(**fields)
    else:
        config = dataclasses.replace(config, **fields) if fields else config
        recorded = config.to_dict()
    if config.max_steps < 0 or config.batch_size < 1 or config.checkpoint_every < 1 or config.log_every < 1:
        raise ValueError(
            "max_steps must be >= 0 and batch_size, checkpoint_every, log_every >= 1; got "
            f"max_steps={config.max_steps}, batch_size={config.batch_size}, "
            f"checkpoint_every={config.checkpoint_every}, log_every={config.log_every}"
        )
    if config.precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {config.precision!r}")
    variant = config.parsed_variant
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    processes = distributed.start(config.device)
    if processes.device.type == "cpu":
        keep_large_allocations()
    try:
        if config.batch_size % processes.world_size:
            raise ValueError(f"batch_size {config.batch_size} does not split evenly over {processes.world_size} processes")
        return _train(processes, config, variant, progress=progress, recorded=recorded,
                      command=command if command is not None else list(sys.argv))
    finally:
        distributed.stop(processes)


def _train(processes: distributed.Processes, config: TrainingConfig, variant: Variant, *, progress: bool,
           recorded: dict | None, command: list[str]) -> dict:
    run_dir = Path(config.run_dir)
    model_preset, unet_overrides, init_from, seed = config.model_preset, config.unet_overrides, config.init_from, config.seed
    batch_size, lr, warmup_steps, max_steps = config.batch_size, config.lr, config.warmup_steps, config.max_steps
    device = processes.device
    resume_from = checkpoint.latest_checkpoint(run_dir)
    _seed_everything(seed)  # every rank builds the same initial network
    if resume_from is not None:
        saved = _read_json(run_dir / RUN_FILE)
        model = _run_network(saved)
        _warn_if_not_preset(processes, model, model_preset, unet_overrides, f"{run_dir} (resumed)")
    else:
        model = _initial_model(model_preset, unet_overrides, variant, init_from)
        if init_from is not None:
            _warn_if_not_preset(processes, model, model_preset, unet_overrides, f"init_from {init_from}")
    run_record = {
        "model_preset": model_preset,
        "unet_overrides": unet_overrides,
        "unet": model.unet.config.to_dict(),
        "variant": variant.name,
        "init_from": None if init_from is None else str(init_from),
        "init_provenance": None if init_from is None or resume_from is not None else model.provenance,
        "batch_size": batch_size,
        "seed": seed,
        "world_size": processes.world_size,
        "config": recorded,
        "command": command,
    }
    if resume_from is not None:
        _check_same_run(run_dir, run_record)
    elif processes.is_main:
        _write_json_atomic(run_dir / RUN_FILE, run_record)

    network = model.to(device).train()
    alphas_cumprod = _training_alphas_cumprod(network).to(device)
    ema = EMA(network, half_life_samples=config.ema_half_life_samples, rampup=config.ema_rampup)
    optimizer = torch.optim.AdamW(
        network.parameters(), lr=learning_rate(0, base_lr=lr, warmup_steps=warmup_steps),
        betas=config.adam_betas, weight_decay=config.weight_decay,
    )
    per_rank_batch = batch_size // processes.world_size
    batches = _make_batches(config.data, variant=variant, batch_size=per_rank_batch, seed=seed, rank=processes.rank,
                            world_size=processes.world_size)
    _seed_everything(seed * 1_000_003 + processes.rank)

    step = 0
    if resume_from is not None:
        state = checkpoint.load_checkpoint(resume_from)
        if state["world_size"] != processes.world_size:
            raise ValueError(
                f"{resume_from} was written by {state['world_size']} processes; resume it with the same number "
                f"(now {processes.world_size}) so the data order continues"
            )
        network.load_state_dict(state["network"])
        ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        rank_state = state["ranks"][processes.rank]
        batches.load_state_dict(rank_state["data"])
        _set_rng_state(rank_state["rng"])
        step = int(state["step"])
        if processes.is_main:
            print(f"resuming from checkpoint {resume_from.name} (step {step})", flush=True)
            _truncate_log(run_dir / LOG_FILE, step)

    trained = DistributedDataParallel(network, device_ids=[device.index] if device.type == "cuda" else None) \
        if processes.distributed else network
    loss_fn = TrainingLoss(config.loss)
    use_bf16 = resolve_precision(config.precision, device) == "bf16"
    if processes.is_main and config.precision == "auto":
        print(f"precision auto: {'bf16' if use_bf16 else 'fp32'} on {device}", flush=True)
    validator = _Validator(config, variant, run_dir, data_size=_data_size(config.data)) \
        if config.validate_every and processes.is_main else None
    if validator is not None and resume_from is not None:
        _truncate_log(run_dir / VALIDATION_FILE, step)
    elif validator is not None:
        validator(0, ema, network)  # the curve's origin: the weights the run starts from
    bar = _progress_bar(processes.is_main and progress, step, max_steps)
    log_loss = torch.zeros((), device=device)
    log_parts: dict[str, torch.Tensor] = {}
    log_steps, log_start = 0, time.perf_counter()
    grad_norm = torch.zeros((), device=device)
    stop = _StopRequest()

    try:
        while step < max_steps:
            batch = next(batches)
            x0 = batch["x0"].to(device, non_blocking=True)
            cond = batch.get("cond")
            cond = None if cond is None else cond.to(device, non_blocking=True)
            t, noise = _timesteps_and_noise(seed, step, processes.rank, x0, len(alphas_cumprod))
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_bf16):
                loss, parts = loss_fn(trained, x0, cond, t.to(device), noise.to(device), alphas_cumprod=alphas_cumprod,
                                      generator=_loss_generator(seed, step, processes.rank))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(network.parameters(), config.grad_clip or math.inf)
            step_lr = learning_rate(step, base_lr=lr, warmup_steps=warmup_steps)
            for group in optimizer.param_groups:
                group["lr"] = step_lr
            optimizer.step()
            ema.update(network, batch_size=batch_size)
            step += 1
            log_loss += loss.detach().float()
            if not loss_fn.is_plain:
                for key, value in parts.items():
                    log_parts[key] = log_parts.get(key, torch.zeros((), device=device)) + value.float()
            log_steps += 1
            if bar is not None:
                bar.update(1)

            if step % config.log_every == 0 or step == max_steps:
                mean_loss = float(distributed.mean_over_ranks(processes, log_loss / log_steps))
                if not math.isfinite(mean_loss):
                    raise FloatingPointError(f"training loss became {mean_loss} by step {step} ({run_dir})")
                elapsed = time.perf_counter() - log_start
                entry = {
                    "step": step,
                    "samples": ema.samples_seen,
                    "loss": mean_loss,
                    "lr": step_lr,
                    "grad_norm": float(grad_norm),
                    "samples_per_s": log_steps * batch_size / max(elapsed, 1e-9),
                    "time": time.time(),
                }
                for key, total in sorted(log_parts.items()):
                    entry[key] = float(distributed.mean_over_ranks(processes, total / log_steps))
                log_parts = {}
                if processes.is_main:
                    _append_log(run_dir / LOG_FILE, entry)
                    if bar is not None:
                        bar.set_postfix(loss=f"{mean_loss:.4f}", refresh=False)
                log_loss.zero_()
                log_steps, log_start = 0, time.perf_counter()

            stopping = stop.agreed(processes)
            if step % config.checkpoint_every == 0 or step == max_steps or stopping:
                _save(processes, run_dir, step, network, ema, optimizer, batches, config.keep_checkpoints)
            if validator is not None and step % config.validate_every == 0:
                validator(step, ema, network)
            if stopping:
                break
    finally:
        stop.restore()

    if bar is not None:
        bar.close()
    return {"step": step, "samples_seen": ema.samples_seen, "run_dir": str(run_dir)}


class _StopRequest:
    """SIGTERM/SIGINT end training after the current step, with a checkpoint (not mid-step).

    Under DDP the ranks agree each step (any rank signalled: all stop), so none waits forever.
    """

    def __init__(self):
        self.requested = False
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                self._previous[signum] = signal.signal(signum, self._request)

    def _request(self, signum, frame):
        self.requested = True

    def agreed(self, processes: distributed.Processes) -> bool:
        if not processes.distributed:
            return self.requested
        flag = torch.tensor(float(self.requested), device=processes.device)
        return bool(distributed.mean_over_ranks(processes, flag) > 0)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def export_ema(run_dir: str | Path, dest: str | Path, *, dtype: torch.dtype = torch.float32,
               command: list[str] | None = None, resolution: int | None = None) -> Path:
    """Write the EMA weights of `run_dir`'s newest checkpoint as a matview checkpoint at `dest`.

    dest gets config.json + model.safetensors (`matview.diffusion.models.save`; weights stored as
    `dtype`, e.g. float16 to halve the file — loading upcasts to float32), with provenance:
    the run's config and command, steps and samples trained, the checkpoint it came from, and
    `resolution`: the replicate size captures default to (None: the training resolution).
    """
    from matview.diffusion import models

    if not dtype.is_floating_point:
        raise ValueError(f"export dtype must be a floating-point type, got {dtype}")
    if resolution is not None and (not isinstance(resolution, int) or resolution < 8):
        raise ValueError(f"export resolution must be an integer >= 8, got {resolution!r}")
    run_dir = Path(run_dir)
    model, record, state, source = _ema_model(run_dir)
    model = model.to(dtype)
    provenance = {
        "trained_by": "training.loop.training_loop",
        "run": record,
        "steps": int(state["step"]),
        "samples_seen": int(state["ema"]["samples_seen"]),
        "checkpoint": source.name,
        "ema_half_life_samples": state["ema"]["half_life_samples"],
        "export_command": command if command is not None else list(sys.argv),
        "export_dtype": str(dtype).removeprefix("torch."),
    }
    if resolution is not None:
        provenance = {"resolution": resolution, **provenance}
    models.save(model, dest, provenance=provenance)
    return Path(dest)


def _ema_model(run_dir: Path):
    """(model with the EMA weights, run.json record, checkpoint state, checkpoint path)."""
    source = checkpoint.latest_checkpoint(run_dir)
    if source is None:
        raise ValueError(f"{run_dir}: no checkpoint-*.safetensors; not a training run folder (or not started)")
    record = _read_json(run_dir / RUN_FILE)
    model = _run_network(record)
    state = checkpoint.load_checkpoint(source)
    ema = EMA(model, half_life_samples=state["ema"]["half_life_samples"])
    ema.load_state_dict(state["ema"])
    ema.copy_to(model)
    return model, record, state, source


# --- the model and the loss (matview's own pieces) ----------------------------------------


def _build(preset: str, variant: Variant | str, overrides: dict | None = None) -> nn.Module:
    from matview.diffusion import models

    return models.build(preset, variant, **_tuples(overrides or {}))


def _run_network(record: dict) -> nn.Module:
    """A fresh network of the architecture a run.json records (its resolved U-Net config)."""
    from matview.diffusion.network import UNetConfig

    if "unet" not in record:  # a run.json without the resolved network: its preset as named
        return _build(record["model_preset"], record["variant"], record.get("unet_overrides"))
    return _build(UNetConfig.from_dict(record["unet"]), record["variant"])


def _tuples(overrides: dict) -> dict:
    return {key: tuple(value) if isinstance(value, list) else value for key, value in overrides.items()}


def _warn_if_not_preset(processes, model: nn.Module, preset: str, overrides: dict | None, what: str) -> None:
    """Say so when a run's network differs from what preset + overrides give today."""
    wanted = _build_config(preset, model.variant, overrides)
    if processes.is_main and wanted is not None and wanted != model.unet.config:
        differing = [key for key, value in wanted.to_dict().items() if model.unet.config.to_dict()[key] != value]
        print(f"note: {what} has a network that differs from preset {preset!r} + overrides today in "
              f"{differing}; training that network as recorded", file=sys.stderr)


def _build_config(preset: str, variant: Variant, overrides: dict | None):
    from matview.diffusion.network import PRESETS
    from matview.diffusion.models import SVBRDF_CHANNELS

    if preset not in PRESETS:
        return None
    return PRESETS[preset].replace(in_channels=SVBRDF_CHANNELS + variant.condition_channels, out_channels=SVBRDF_CHANNELS,
                                   **_tuples(overrides or {}))


def _initial_model(preset: str, overrides: dict | None, variant: Variant, init_from: str | Path | None) -> nn.Module:
    """A fresh model, or `init_from`'s weights widened to `variant` when starting a finetune
    (the finetune keeps init_from's architecture)."""
    if init_from is None:
        return _build(preset, variant, overrides)
    from matview.diffusion import models

    source = Path(init_from)
    if source.is_dir() and checkpoint.latest_checkpoint(source) is not None:
        start = _ema_model(source)[0]
    else:
        start = models.load(init_from)
    if start.variant != variant:
        start = models.widen_input(start, variant)
    return start


def cpu_has_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX-512 BF16 or AMX), from /proc/cpuinfo's flags."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def resolve_precision(precision: str, device: torch.device) -> str:
    """fp32 | bf16 for a config's precision: "auto" is bf16 on CUDA and on CPUs with native bf16
    (measured on this project's AVX-512 BF16 machine: a 128² training step of the small network in
    half the time, losses within 1 %), fp32 elsewhere (emulated bf16 is slower)."""
    if precision != "auto":
        return precision
    return "bf16" if device.type == "cuda" or (device.type == "cpu" and cpu_has_bf16()) else "fp32"


def _loss_generator(seed: int, step: int, rank: int) -> torch.Generator:
    """The CPU generator of the objective's own randomness (the rendering loss's lights) at
    (seed, step, rank); separate from the timesteps and noise, so adding it changes neither."""
    digest = hashlib.sha256(f"matview-train-loss:{seed}:{step}:{rank}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))


def _data_size(data: DataSpec) -> int | None:
    if isinstance(data, dict):
        return data.get("resolution", data.get("size"))
    return None


class _Validator:
    """Validates the EMA weights on fixed sets (`training.validation`) and appends
    {"step", "samples", "size", "results"} to the run's validation.jsonl (main process)."""

    def __init__(self, config: TrainingConfig, variant: Variant, run_dir: Path, *, data_size: int | None):
        settings = dict(config.validation)
        unknown = sorted(set(settings) - {"size", "count", "sets", "samples"})
        if unknown:
            raise ValueError(f"unknown validation settings {unknown}; known: size, count, sets, samples")
        self.samples = bool(settings.get("samples", False))
        self.size = int(settings.get("size") or data_size or 128)
        self.count = int(settings.get("count", 16))
        self.names = settings.get("sets")
        self.variant, self.path = variant, run_dir / VALIDATION_FILE
        # imported and built now, not at the first validation: a long run must not import code
        # that has changed on disk since it started
        from training import validation

        self._validate, self._sample = validation.validate, validation.sampled_dome_scores
        self._sample_set_name = validation.SAMPLE_SET
        names = self.names if self.names is not None else validation.SET_NAMES
        self._sets = validation.build_sets(self.variant, size=self.size, count=self.count, names=names)
        self._photo_set = next((vset for vset in self._sets if vset.name == "eval-photo"), None)
        if self.samples and self._photo_set is None:
            raise ValueError("validation samples need the eval-photo set (a colocated run with it among the sets)")

    def __call__(self, step: int, ema: EMA, network: nn.Module) -> None:
        averaged = copy.deepcopy(network).to("cpu")
        ema.copy_to(averaged)
        results = self._validate(averaged, self._sets)
        if self.samples:
            results[self._sample_set_name] = self._sample(averaged, self._photo_set)
        _append_log(self.path, {"step": step, "samples": ema.samples_seen, "size": self.size, "results": results})


def _training_alphas_cumprod(network: nn.Module) -> torch.Tensor:
    """ᾱ (T,) of the schedule the network trains on (its config says which)."""
    from matview.diffusion.denoiser import training_alphas_cumprod

    return training_alphas_cumprod(network)


# --- data, randomness ---------------------------------------------------------------------


def _make_batches(data: DataSpec, *, variant: Variant, **placement) -> Iterator[dict]:
    """The batch source; a dict spec gets the run's variant (the conditions it must render)."""
    if isinstance(data, dict):
        kwargs = dict(data)
        factory = _import(kwargs.pop("class_name", "training.pipeline.TrainingBatches"))
        kwargs["variant"] = data_variant = variants.get(kwargs.get("variant", variant))
        if data_variant != variant:
            raise ValueError(f"data variant {data_variant.name!r} differs from the model variant {variant.name!r}")
        return factory(**kwargs, **placement)
    if callable(data):
        return data(**placement)
    raise ValueError(f"data must be a dict of TrainingBatches arguments or a callable, got {type(data).__name__}")


def _import(dotted: str):
    """The object named "package.module.Name"."""
    import importlib

    module_name, _, name = dotted.rpartition(".")
    try:
        return getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise ValueError(f"data class_name {dotted!r}: cannot import it ({error})") from error


def _timesteps_and_noise(seed: int, step: int, rank: int, x0: torch.Tensor, num_timesteps: int):
    """t (b,) int64 and noise like x0, a pure function of (seed, step, rank), on the CPU."""
    digest = hashlib.sha256(f"matview-train:{seed}:{step}:{rank}".encode()).digest()
    generator = torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
    t = torch.randint(0, num_timesteps, (x0.shape[0],), generator=generator)
    noise = torch.randn(x0.shape, generator=generator, dtype=torch.float32)
    return t, noise


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --- checkpoints, run record, logs --------------------------------------------------------


def _save(processes, run_dir: Path, step: int, network, ema, optimizer, batches, keep: int) -> None:
    ranks = distributed.all_gather_objects(processes, {"data": batches.state_dict(), "rng": _rng_state()})
    if processes.is_main:
        state = {
            "step": step,
            "world_size": processes.world_size,
            "network": network.state_dict(),
            "ema": ema.state_dict(),
            "optimizer": optimizer.state_dict(),
            "ranks": ranks,
        }
        checkpoint.save_checkpoint(state, run_dir, step, keep=keep)
    distributed.barrier(processes)


def _check_same_run(run_dir: Path, record: dict) -> None:
    saved = _read_json(run_dir / RUN_FILE)
    for key in ("model_preset", "variant", "batch_size", "seed", "world_size"):
        if saved.get(key) != record[key]:
            raise ValueError(
                f"{run_dir} holds a run with {key}={saved.get(key)!r}, this call asks for {record[key]!r}; "
                "resume with the run's own settings or choose another --run-dir"
            )


def _read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read the run record ({error})") from error


def _write_json_atomic(path: Path, value: dict) -> None:
    write_text_atomic(path, json.dumps(value, indent=2, default=str))


def _append_log(path: Path, entry: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(entry) + "\n")


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past `step` (written after the checkpoint a resumed run starts from)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
    write_text_atomic(path, "".join(line + "\n" for line in kept))


def read_log(run_dir: str | Path) -> list[dict]:
    """The entries of a run's log.jsonl, oldest first."""
    path = Path(run_dir) / LOG_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _progress_bar(enabled: bool, step: int, max_steps: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=max_steps, initial=step, unit="step", dynamic_ncols=True,
                mininterval=1.0 if sys.stderr.isatty() else 30.0)
