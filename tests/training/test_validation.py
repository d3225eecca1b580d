"""The deterministic validation metric (training.validation): the same numbers twice, in a run
and in the same run resumed, the constants it compares with, and its paired comparison."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from matview.capture.baselines import photo_as_diffuse
from matview.core.materials import load_material
from matview.diffusion.models import build
from matview.evaluation.evaluate import map_errors
from training import loop, validation

SHARED_MATERIALS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "materials"
needs_shared = pytest.mark.skipif(not SHARED_MATERIALS.is_dir(), reason="needs ../shared/data/materials")


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return build("tiny", "colocated").eval()


def test_validation_gives_the_same_numbers_twice(tiny_model):
    sets = validation.build_sets("colocated", size=16, count=3, names=["procedural"])
    again = validation.build_sets("colocated", size=16, count=3, names=["procedural"])
    assert torch.equal(sets[0].x0, again[0].x0) and torch.equal(sets[0].cond, again[0].cond)
    first = validation.validate(tiny_model, sets, timesteps=(999, 100))
    second = validation.validate(tiny_model, again, timesteps=(999, 100))
    assert first == second
    row = first["procedural"]["t"][999]
    assert len(row["v_loss"]) == 3 and all(value > 0 for value in row["v_loss"])
    # another model gives other numbers: the metric sees the weights
    torch.manual_seed(1)
    other = validation.validate(build("tiny", "colocated").eval(), sets, timesteps=(999,))
    assert other["procedural"]["t"][999]["v_loss"] != row["v_loss"]


def test_the_noise_of_a_material_does_not_depend_on_the_set_size():
    small = validation.build_sets("colocated", size=16, count=2, names=["procedural"])[0]
    large = validation.build_sets("colocated", size=16, count=4, names=["procedural"])[0]
    assert torch.equal(small.noise(), large.noise()[:2])


@needs_shared
def test_the_eval_sets_constants_are_the_evals_photo_and_flat_baselines(tiny_model):
    sets = validation.build_sets("colocated", size=16, names=["eval-photo"])
    (vset,) = sets
    assert vset.x0.shape[0] == 19
    result = validation.validate(tiny_model, sets, timesteps=(999,))["eval-photo"]
    folder = sorted(SHARED_MATERIALS.glob("materialgan-*"))[0]
    reference = load_material(folder, 16).tensor
    expected = map_errors(reference, photo_as_diffuse(vset.photos[0])[None])
    for name in ("diffuse", "roughness", "normals"):
        assert result["constants"][name][0] == pytest.approx(float(expected[f"rmse_{name}"][0]), rel=1e-5)


def test_compare_gives_the_paired_difference_and_its_standard_error():
    def result(values):
        return {"s": {"count": len(values), "t": {999: {"roughness": values, "v_loss": values}}}}

    baseline, candidate = result([0.3, 0.2, 0.4, 0.1]), result([0.2, 0.2, 0.3, 0.0])
    difference = validation.compare(baseline, candidate, "s", 999, "roughness")
    assert difference["mean"] == pytest.approx(-0.075)
    assert difference["better"] == 3 and difference["count"] == 4
    assert difference["se"] == pytest.approx(0.025)  # differences -0.1, 0, -0.1, -0.1: sd 0.05, /sqrt(4)
    with pytest.raises(ValueError, match="materials"):
        validation.compare(baseline, result([0.1]), "s", 999, "roughness")


def run(run_dir, steps):
    return loop.training_loop(
        run_dir=run_dir, model_preset="tiny", variant="colocated", batch_size=2, max_steps=steps, lr=1e-3,
        warmup_steps=1, checkpoint_every=2, log_every=1, seed=5, device="cpu", progress=False, command=["test"],
        data={"resolution": 16, "sources": ["procedural"], "num_workers": 0}, validate_every=2,
        validation={"size": 16, "count": 2, "sets": ["procedural"]},
        loss={"render_weight": 0.5, "map_weights": {"roughness": 2}},
    )


def test_a_resumed_run_continues_the_validation_curve_exactly(tmp_path):
    run(tmp_path / "straight", 4)
    run(tmp_path / "resumed", 2)
    run(tmp_path / "resumed", 4)
    lines = [[json.loads(line) for line in (tmp_path / name / loop.VALIDATION_FILE).read_text().splitlines()]
             for name in ("straight", "resumed")]
    assert [entry["step"] for entry in lines[1]] == [0, 2, 4]
    assert lines[0] == lines[1]
    assert lines[0][0]["results"] != lines[0][2]["results"]  # training moved the EMA
    entries = loop.read_log(tmp_path / "straight")
    assert {"v_loss", "render_loss"} <= set(entries[0])
    # the curve tools read it: a table row per validation, the first without a paired difference
    from training import curves

    table = curves.validation_table([tmp_path / "straight"], set_name="procedural")
    assert table.count("| straight |") == 3 and "± 0.0000 |" in table.splitlines()[2]
    png = curves.plot_validation([tmp_path / "straight"], tmp_path / "curve.png", sets=("procedural",))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_fresh_clone_continues_the_curve_from_the_shipped_weights(tmp_path):
    """What a new machine has is the exported model (the embedded weights in git), not the run
    folder: a run started from it (`init_from`, the EMA kept as the start, no ramp-up) begins
    its curve where the exported run's ended, and then moves on."""
    run(tmp_path / "first", 4)
    loop.export_ema(tmp_path / "first", tmp_path / "shipped", command=["test"])
    continued = tmp_path / "fresh-clone-run"
    loop.training_loop(
        run_dir=continued, model_preset="tiny", variant="colocated", batch_size=2, max_steps=2, lr=1e-3,
        warmup_steps=1, checkpoint_every=2, log_every=1, seed=6, device="cpu", progress=False, command=["test"],
        data={"resolution": 16, "sources": ["procedural"], "num_workers": 0}, validate_every=2,
        validation={"size": 16, "count": 2, "sets": ["procedural"]}, init_from=str(tmp_path / "shipped"),
        ema_rampup=None,
    )
    before = [json.loads(line) for line in (tmp_path / "first" / loop.VALIDATION_FILE).read_text().splitlines()]
    after = [json.loads(line) for line in (continued / loop.VALIDATION_FILE).read_text().splitlines()]
    assert [entry["step"] for entry in after] == [0, 2]
    assert after[0]["results"] == before[-1]["results"]
    assert after[1]["results"] != after[0]["results"]


def test_the_condition_ablations_zero_or_swap_the_photos(tiny_model):
    (vset,) = validation.build_sets("colocated", size=16, count=3, names=["procedural"])
    zero, swap = validation.ablated(vset, "zero"), validation.ablated(vset, "swap")
    assert torch.equal(zero.x0, vset.x0) and not zero.cond.any()
    assert torch.equal(swap.cond[1], vset.cond[0]) and torch.equal(swap.photos[0], vset.photos[2])
    assert validation.ablated(vset, "as-is") is vset
    with pytest.raises(ValueError, match="ablation"):
        validation.ablated(vset, "blur")


@needs_shared
def test_the_sampled_shadow_of_the_eval_is_deterministic(tiny_model):
    (vset,) = validation.build_sets("colocated", size=32, names=["eval-photo"])
    vset = validation.ValidationSet(vset.name, vset.x0[:2], vset.cond[:2], vset.photos[:2])
    first = validation.sampled_dome_scores(tiny_model, vset, seeds=2, steps=2, lights=2)
    assert first == validation.sampled_dome_scores(tiny_model, vset, seeds=2, steps=2, lights=2)
    assert first["count"] == 2 and all(0 < value < 2 for value in first["dome_lpips"])
    summary = validation.summarise({validation.SAMPLE_SET: first})[validation.SAMPLE_SET]
    assert summary["dome_lpips"] == pytest.approx(sum(first["dome_lpips"]) / 2)
