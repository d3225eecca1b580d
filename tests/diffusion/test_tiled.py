"""Issue 16, tiled diffusion: windows cover the image, blending weights sum to one, a window
covering the whole image is plain sampling, and each window sees its own part of the condition."""

from __future__ import annotations

import pytest
import torch

from matview.diffusion import models
from matview.capture import capture
from matview.diffusion.tiled import TiledDenoiser, ramp, window_starts
from matview.render import render_colocated
from tests.synthetic_materials import smooth_material

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("size, window, overlap", [(64, 32, 8), (100, 32, 8), (96, 32, 0), (33, 32, 16), (32, 32, 8)])
def test_windows_cover_the_image_with_the_overlap(size, window, overlap):
    starts = window_starts(size, window, overlap)
    assert starts[0] == 0 and starts[-1] + window == max(size, window)
    assert all(later - earlier <= window - overlap for earlier, later in zip(starts, starts[1:]))


def test_blending_weights_sum_to_one():
    """The blend of estimates that all say c is c everywhere: normalised weights sum to 1."""
    calls = []

    def constant(x, sigma, cond):
        calls.append(x.shape)
        return torch.full_like(x, 0.25) + cond[:, :1] * 0

    tiled = TiledDenoiser(constant, window=16, overlap=6, batch_size=3)
    x, cond = torch.randn(2, 10, 40, 56), torch.zeros(1, 4, 40, 56)
    out = tiled(x, torch.tensor(1.0), cond)
    assert torch.allclose(out, torch.full_like(out, 0.25), atol=1e-6)
    assert all(shape[2:] == (16, 16) for shape in calls) and sum(shape[0] for shape in calls) == 2 * len(tiled.windows(40, 56))
    weights = torch.zeros(40, 56, dtype=torch.float64)
    for top, left, weight in tiled.windows(40, 56):
        weights[top:top + 16, left:left + 16] += weight
    assert (weights > 0).all() and ramp(16, 6, True, True).min() > 0


def test_each_window_sees_its_own_crop_of_state_and_condition():
    """An identity-like denoiser (returns its input plus the condition) gives back the full
    state plus the full condition: crops were taken and put back at the same place."""
    def echo(x, sigma, cond):
        return x + cond[:, :1]

    x, cond = torch.randn(3, 10, 48, 48), torch.randn(1, 2, 48, 48)
    out = TiledDenoiser(echo, window=16, overlap=4)(x, torch.tensor(0.5), cond)
    assert torch.allclose(out, x + cond[:, :1], atol=1e-5)


def test_a_window_covering_the_image_is_plain_sampling(tmp_path):
    model = models.save(models.build("tiny", "colocated"), tmp_path / "model")
    photo = render_colocated(smooth_material(5, 64), 2.414).clamp(0, 1)
    common = dict(variant="colocated", seeds=[0, 1], steps=3, model=str(model), resolution=64, device="cpu", progress=False)
    plain = capture(photo, tile=0, **common)
    covering = capture(photo, tile=64, **common)
    assert plain.settings["tile"] is None and covering.settings["tile"] is None
    assert torch.equal(plain.replicates, covering.replicates)
    tiled = capture(photo, tile=32, tile_overlap=8, **common)
    assert tiled.settings["tile"] == 32 and tiled.settings["tile_overlap"] == 8
    assert tiled.replicates.shape == plain.replicates.shape and torch.isfinite(tiled.replicates).all()
    assert not torch.equal(tiled.replicates, plain.replicates)
    with pytest.raises(ValueError, match="tile must be a window size"):
        capture(photo, tile=-3, **common)


def test_cli_tiles_a_large_capture(tmp_path):
    import json

    from matview.cli import main
    from matview.core.io import read_image, write_image

    model = models.save(models.build("tiny", "colocated"), tmp_path / "model")
    photo = render_colocated(smooth_material(5, 64), 2.414).clamp(0, 1)
    write_image(tmp_path / "flash.png", photo.pow(1 / 2.2).permute(1, 2, 0))
    assert main(["capture", str(tmp_path / "flash.png"), "--model", str(model), "--resolution", "64", "--tile", "32",
                 "--num-seeds", "2", "--steps", "2", "--quiet", "--device", "cpu", "--max-memory", "0.05",
                 "-o", str(tmp_path / "out")]) == 0
    assert read_image(tmp_path / "out" / "seed-0000" / "diffuse.png").shape[:2] == (64, 64)
    assert json.loads((tmp_path / "out" / "ranking.json").read_text())[0]["seed"] in (0, 1)
    with pytest.raises(SystemExit):   # argparse: a bad limit is refused before any work
        main(["capture", str(tmp_path / "flash.png"), "--max-memory", "0", "-o", str(tmp_path / "bad")])


def test_tiled_batches_fit_the_memory_budget(monkeypatch):
    from matview.capture import runtime as pipeline  # memory planning (matview.capture.runtime)

    model, cpu = models.build("tiny", "colocated"), torch.device("cpu")
    per_window = pipeline.activation_bytes(model, 256)
    stack = 10 * 2048**2 * 4
    per_replicate = pipeline.TILED_STATE_STACKS * stack
    results = 10 * stack                                            # the finished replicates, kept
    budget = results + 4 * (per_replicate + per_window) + per_window    # room for a batch of 4
    batch, windows = pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu, memory=budget)
    assert batch == 4 and results + batch * (per_replicate + windows * per_window) <= budget
    assert pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu, memory=budget - results)[0] < 4
    batch, windows = pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu, memory=100 * budget)
    assert batch == 10 and windows == pipeline.MAX_WINDOWS_PER_CALL // 10
    guided, _ = pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu, memory=budget, guided=True)
    assert guided < 4                                                # guidance holds more per replicate
    assert pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu, memory=budget, batch_size=7)[0] == 7
    assert pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu, memory=1)[0] == 1   # at least one
    monkeypatch.setattr(pipeline, "available_memory", lambda device: 2 * budget)      # default: half of it
    assert pipeline.plan_tiled_batches(model, 2048, 256, 10, cpu)[0] == 4


def test_a_tiled_capture_over_its_memory_budget_samples_in_batches(tmp_path):
    model = models.save(models.build("tiny", "colocated"), tmp_path / "model")
    photo = render_colocated(smooth_material(5, 64), 2.414).clamp(0, 1)
    common = dict(variant="colocated", seeds=[0, 1, 2], steps=2, model=str(model), resolution=64, device="cpu",
                  progress=False, tile=32, photo_guidance=0.0)
    together = capture(photo, **common)
    batched = capture(photo, max_memory=1, **common)
    assert together.settings["batch_size"] == 3 and batched.settings["batch_size"] == 1
    # equal up to the rounding of batched convolutions, which this untrained network's wild maps
    # magnify past 2e-4 in single values (CI: 6e-4 once in 86,016); a wrong seed or window is ~1
    torch.testing.assert_close(batched.replicates, together.replicates, atol=2e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="max_memory must be a positive number of bytes"):
        capture(photo, max_memory=0, **common)
