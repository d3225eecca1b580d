"""Train from a notebook: `train_with_live_plot(config)` runs `python -m training.train` in a
child process (so Ctrl-C / "interrupt kernel" stops it with a checkpoint, and resuming is
calling it again) and redraws the run's loss curve while it trains.

    from training.configs import TrainingConfig
    from training.live import train_with_live_plot
    config = TrainingConfig(name="demo", model_preset="tiny", variant="colocated", max_steps=200,
                            data={"resolution": 64, "sources": ["procedural"]})
    train_with_live_plot(config)                 # trains, plotting as it goes
    train_with_live_plot(config, max_steps=400)  # resumes from the newest checkpoint
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from training.configs import TrainingConfig
from training.loop import read_log


def loss_figure(run_dirs: list[str | os.PathLike], *, window: int = 20):
    """A matplotlib Figure of each run's logged loss against the optimiser step (faint: raw,
    solid: trailing moving average over `window` log lines), log scale."""
    from matplotlib.figure import Figure

    from training.curves import moving_average

    figure = Figure(figsize=(6.4, 3.4), layout="constrained")
    axes = figure.subplots()
    for run_dir in run_dirs:
        log = read_log(run_dir)
        steps, losses = [e["step"] for e in log], [e["loss"] for e in log]
        line, = axes.plot(steps, moving_average(losses, window), label=f"{Path(run_dir).name} ({len(log)} log lines)")
        axes.plot(steps, losses, color=line.get_color(), alpha=0.25, linewidth=0.8)
    axes.set_xlabel("optimiser step")
    axes.set_ylabel("v-prediction MSE")
    axes.set_yscale("log")
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=8)
    return figure


def write_config(config: TrainingConfig, path: str | os.PathLike) -> Path:
    """Write `config` as the JSON file `python -m training.train PATH` reads; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    return path


def train_command(config_path: str | os.PathLike, **overrides: Any) -> list[str]:
    """`python -m training.train CONFIG --no-progress` with `--field VALUE` per override."""
    command = [sys.executable, "-m", "training.train", str(config_path), "--no-progress"]
    for name, value in overrides.items():
        command += [f"--{name.replace('_', '-')}", str(value)]
    return command


def train_with_live_plot(config: TrainingConfig, *, refresh: float = 2.0, window: int = 20,
                         on_update: Callable[[list[dict]], None] | None = None, **overrides: Any) -> list[dict]:
    """Train (or resume) `config` in a child process up to its `max_steps` (fields in
    `overrides` win, e.g. max_steps=400) and return the run's log entries.

    Every `refresh` seconds the loss curve is redrawn in the notebook output (IPython) or, with
    `on_update`, the log entries go to it instead. Interrupting (KeyboardInterrupt) asks the
    trainer to stop: it checkpoints the current step, and a later call resumes. The config is
    written to `<run_dir>/config.json`; RuntimeError with the trainer's output if it fails.
    """
    config = dataclasses.replace(config, **overrides) if overrides else config
    run_dir = Path(config.run_dir)
    config_path = write_config(config, run_dir / "config.json")
    show = on_update or _Display(run_dir, window).update
    log_path = run_dir / "trainer.log"
    with open(log_path, "wb") as output:
        process = subprocess.Popen(train_command(config_path), stdout=output, stderr=subprocess.STDOUT,
                                   env={**os.environ, "PYTHONPATH": _python_path()})
        try:
            while process.poll() is None:
                time.sleep(refresh)
                show(read_log(run_dir))
        except KeyboardInterrupt:
            process.send_signal(signal.SIGTERM)
            process.wait()
            raise
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    log = read_log(run_dir)
    show(log)
    if process.returncode != 0:
        raise RuntimeError(f"training exited with {process.returncode}:\n{log_path.read_text(errors='replace')[-3000:]}")
    return log


def _python_path() -> str:
    """PYTHONPATH for the trainer: this checkout's root first, so `training` resolves to it."""
    root = str(Path(__file__).resolve().parents[1])
    return os.pathsep.join([root, *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])


class _Display:
    """One notebook output, redrawn in place with the run's loss curve when its log grows."""

    def __init__(self, run_dir: Path, window: int):
        self.run_dir, self.window, self.handle, self.shown = run_dir, window, None, 0

    def update(self, log: list[dict]) -> None:
        if not log or len(log) == self.shown:
            return
        import io

        from IPython.display import Image, display

        buffer = io.BytesIO()
        loss_figure([self.run_dir], window=self.window).savefig(buffer, format="png", dpi=90)
        image = Image(buffer.getvalue())
        if self.handle is None:
            self.handle = display(image, display_id=True)
        else:
            self.handle.update(image)
        self.shown = len(log)
