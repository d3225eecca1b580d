"""training.live: the loss figure plots each run's log, the trainer command carries the
overrides, and a failing run raises with the trainer's own message (the training notebook's test
covers a run, its live plot and its resumption)."""

from __future__ import annotations

import json
import sys

import pytest

from training.configs import TrainingConfig
from training.live import loss_figure, train_command, train_with_live_plot


def test_loss_figure_draws_raw_and_smoothed_loss_per_run(tmp_path):
    for name, losses in [("a", [1.0, 0.5, 0.25]), ("b", [0.8, 0.4])]:
        (tmp_path / name).mkdir()
        (tmp_path / name / "log.jsonl").write_text("".join(json.dumps({"step": i + 1, "loss": v}) + "\n" for i, v in enumerate(losses)))
    figure = loss_figure([tmp_path / "a", tmp_path / "b"], window=2)
    (axes,) = figure.axes
    lines = axes.get_lines()
    assert len(lines) == 4 and list(lines[1].get_ydata()) == [1.0, 0.5, 0.25]     # raw values of run a
    assert list(lines[0].get_ydata()) == [1.0, 0.75, 0.375]                         # its moving average
    assert [t.get_text() for t in axes.get_legend().get_texts()] == ["a (3 log lines)", "b (2 log lines)"]


def test_train_command_spells_overrides_as_flags():
    assert train_command("c.json", max_steps=7, batch_size=2) == [
        sys.executable, "-m", "training.train", "c.json", "--no-progress", "--max-steps", "7", "--batch-size", "2"]


def test_a_failing_run_raises_with_the_trainers_output(tmp_path):
    config = TrainingConfig(name="bad", run_dir=str(tmp_path / "run"), model_preset="tiny", variant="colocated",
                            data={"sources": [str(tmp_path / "no-such-folder")], "resolution": 32, "num_workers": 0},
                            batch_size=2, max_steps=1, device="cpu", num_threads=1)
    updates = []
    with pytest.raises(RuntimeError, match="training exited with") as error:
        train_with_live_plot(config, refresh=0.2, on_update=updates.append)
    assert "no-such-folder" in str(error.value)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["name"] == "bad" and updates
