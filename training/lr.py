"""Learning rate as a pure function of the optimiser step (STYLE item 10)."""

from __future__ import annotations


def learning_rate(step: int, *, base_lr: float, warmup_steps: int) -> float:
    """The learning rate for optimiser step `step` (0-based): linear warm-up, then constant.

    Step 0 uses base_lr / warmup_steps and step warmup_steps - 1 reaches base_lr, as in the
    paper's "lr 2e-5 with linear warm-up". warmup_steps = 0 means no warm-up.
    """
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if base_lr < 0:
        raise ValueError(f"base_lr must be >= 0, got {base_lr}")
    if warmup_steps < 0:
        raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
    if warmup_steps == 0:
        return base_lr
    return base_lr * min(1.0, (step + 1) / warmup_steps)
