"""Capture end to end (API and `matview capture`), ranking by render error, seed reproducibility."""

import json
import math

import numpy as np
import pytest
import torch

from matview.core.geometry import fov_to_distance
from matview.diffusion import models
from matview.capture import CaptureResult, capture
from matview.cli import main
from matview.core.io import write_image
from matview.capture.ranking import capture_lighting_renders, ranks, render_errors
from matview.render import render_colocated
from matview.capture.selection import FEATURES
from tests.synthetic_materials import smooth_svbrdf

SIZE = 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory):
    """Freshly built tiny models (untrained), saved as checkpoint folders per variant."""
    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    paths = {}
    for variant in ("colocated", "natural", "flash-no-flash"):
        paths[variant] = models.save(models.build("tiny", variant), root / variant)
    return paths


@pytest.fixture(scope="module")
def photo_path(tmp_path_factory):
    """A synthetic flash photo (8-bit, gamma 2.2, not square) of a known SVBRDF."""
    svbrdf = smooth_svbrdf(48)
    linear = render_colocated(svbrdf, 2.414)[:, :, 4:44]  # 48 x 40
    path = tmp_path_factory.mktemp("photos") / "flash.png"
    write_image(path, linear.clamp(0, 1).pow(1 / 2.2).permute(1, 2, 0))
    return path


def run_cli(*argv):
    return main(["capture", *map(str, argv)])


def test_cli_writes_ranked_replicates(model_dirs, photo_path, tmp_path, capsys):
    out = tmp_path / "out"
    # photo guidance off: the CLI's threads round an untrained network differently from the
    # test's one thread, and the guidance's fit of its wild maps magnifies that past 1e-5
    code = run_cli(photo_path, "--variant", "colocated", "--seeds", "4,0,17", "--steps", "4", "--model",
                   model_dirs["colocated"], "--resolution", SIZE, "--device", "cpu", "--fov", "45",
                   "--photo-guidance", "0", "-o", out)
    assert code == 0
    table = capsys.readouterr().out
    assert "rank  seed  render error" in table and "seed-0017" in table
    ranking = json.loads((out / "ranking.json").read_text())
    assert [set(row) for row in ranking] == [{"seed", "render_error", "rank", "features", "baked_light"}] * 3
    assert all(set(row["features"]) == set(FEATURES) for row in ranking)   # what the rankers choose by
    assert [row["rank"] for row in ranking] == [1, 2, 3]
    assert sorted(row["seed"] for row in ranking) == [0, 4, 17]
    errors = [row["render_error"] for row in ranking]
    assert errors == sorted(errors) and all(e > 0 for e in errors)
    for seed in (0, 4, 17):
        folder = out / f"seed-{seed:04d}"
        assert sorted(p.name for p in folder.iterdir()) == ["diffuse.png", "normals.png", "roughness.png", "specular.png"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporaries left

    # the same capture through the API gives the same replicates, errors and ranks
    # (at the --fov's distance: the flash geometry is estimated at it)
    result = capture(photo_path, variant="colocated", seeds=[4, 0, 17], steps=4, model=str(model_dirs["colocated"]),
                     resolution=SIZE, device="cpu", progress=False, photo_guidance=0.0, camera_distance=fov_to_distance(45))
    assert [(r["seed"], r["rank"]) for r in result.ranking()] == [(r["seed"], r["rank"]) for r in ranking]
    assert [r["render_error"] for r in result.ranking()] == pytest.approx(errors, rel=1e-5)
    torch.testing.assert_close(result.render_errors, render_errors(result.replicates, result.inputs, "colocated",
                                                                   camera_distance=fov_to_distance(45),
                                                                   flash=result.flash))


def test_a_capture_over_an_earlier_one_replaces_its_seed_folders(model_dirs, photo_path, tmp_path):
    out = tmp_path / "out"
    common = dict(variant="colocated", steps=1, model=str(model_dirs["colocated"]), resolution=SIZE, device="cpu",
                  progress=False, out=out)
    capture(photo_path, seeds=[0, 1, 2], **common)
    (out / "notes.txt").write_text("mine")
    (out / "seed-0099").mkdir()  # not listed by the earlier ranking: not the capture's to remove
    capture(photo_path, seeds=[2, 5], **common)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "ranking.json", "seed-0002", "seed-0005", "seed-0099"]
    assert sorted(row["seed"] for row in json.loads((out / "ranking.json").read_text())) == [2, 5]


def test_bf16_precision_on_cpu(model_dirs, photo_path):
    # the network's arithmetic alone (photo guidance's fit of an untrained network's maps magnifies it)
    common = dict(variant="colocated", seeds=[3], steps=2, model=str(model_dirs["colocated"]), resolution=SIZE,
                  device="cpu", progress=False, photo_guidance=0.0)
    full = capture(photo_path, precision="fp32", **common)
    half = capture(photo_path, precision="bf16", **common)
    assert full.settings["precision"] == "fp32" and half.settings["precision"] == "bf16"
    assert half.replicates.dtype == torch.float32
    difference = (full.replicates - half.replicates).abs()
    # bf16 arithmetic: close to, but not the same as, float32 (normals renormalise, so single
    # pixels whose raw normal is near zero can turn; this untrained network has many)
    assert 0 < difference[:, :7].max() < 0.02
    assert difference[:, 7:].mean() < 0.02
    with pytest.raises(ValueError, match="precision must be one of auto, fp32, bf16"):
        capture(photo_path, precision="fp16", **common)


def test_seed_reproducible_across_batch_sizes(model_dirs, photo_path):
    # plain sampling; with photo guidance: test_photo_guidance.test_guided_replicates_do_not_depend_on_the_batch
    common = dict(variant="colocated", steps=3, model=str(model_dirs["colocated"]), resolution=SIZE, device="cpu",
                  progress=False, photo_guidance=0.0)
    for precision in ("fp32", "bf16"):
        together = capture(photo_path, seeds=[5, 1, 9], batch_size=3, precision=precision, **common)
        one_by_one = capture(photo_path, seeds=[5, 1, 9], batch_size=1, precision=precision, **common)
        alone = capture(photo_path, seeds=[9], precision=precision, **common)
        # on a CPU the network runs one replicate a call (`runtime.runs_per_item`): the same arithmetic
        assert torch.equal(together.replicates, one_by_one.replicates), precision
        assert torch.equal(together.replicates[2:], alone.replicates), precision
        assert not torch.allclose(together.replicates[0], together.replicates[1])
        torch.testing.assert_close(together.render_errors, one_by_one.render_errors, atol=1e-6, rtol=1e-5)


def test_callback_streams_each_step_with_its_seeds(model_dirs, photo_path):
    events = []
    result = capture(photo_path, variant="colocated", seeds=[2, 3, 8], batch_size=2, steps=3,
                     model=str(model_dirs["colocated"]), resolution=SIZE, device="cpu", progress=False,
                     callback=events.append)
    assert [(e["batch"], e["i"]) for e in events] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert events[0]["seeds"] == [2, 3] and events[-1]["seeds"] == [8]
    assert events[0]["denoised"].shape == (2, 10, SIZE, SIZE) and events[0]["num_batches"] == 2
    assert events[0]["sigma"] > events[1]["sigma"] > events[2]["sigma"]
    assert isinstance(result, CaptureResult) and result.seeds == [2, 3, 8]
    assert result.replicates.shape == (3, 10, SIZE, SIZE)
    assert result.inputs[0].shape == (3, SIZE, SIZE) and result.condition.shape == (6, SIZE, SIZE)
    # replicates obey the map conventions
    maps = result.replicates
    assert maps[:, :7].min() >= 0 and maps[:, :7].max() <= 1 and (maps[:, 9] > 0).all()
    torch.testing.assert_close(maps[:, 7:].norm(dim=1), torch.ones(3, SIZE, SIZE))


def test_preview_shows_the_first_pass_first_replicate_first(model_dirs, photo_path):
    previews, events = [], []
    # the callback's x0 estimates come after photo guidance, the previews before it: compare plain
    common = dict(variant="colocated", seeds=[2, 3, 8, 9, 11], batch_size=4, steps=2, model=str(model_dirs["colocated"]),
                  resolution=SIZE, device="cpu", progress=False, photo_guidance=0.0)
    result = capture(photo_path, callback=events.append, preview=previews.append, **common)
    plain = capture(photo_path, **common)
    assert [p["seeds"] for p in previews] == [[2], [3, 8], [9]]   # the first batch's first pass only (PREVIEW_CHUNKS)
    first_step = events[0]["denoised"]
    # equal up to float rounding of batched convolutions (test_seed_reproducible_across_batch_sizes)
    torch.testing.assert_close(torch.cat([p["denoised"] for p in previews]), first_step, rtol=1e-4, atol=2e-4)
    torch.testing.assert_close(result.replicates, plain.replicates, rtol=1e-4, atol=2e-4)


@pytest.mark.parametrize("variant, count", [("natural", 1), ("flash-no-flash", 2)])
def test_other_variants_capture(model_dirs, photo_path, variant, count, tmp_path):
    result = capture([photo_path] * count, variant=variant, num_seeds=2, steps=2, model=str(model_dirs[variant]),
                     resolution=SIZE, device="cpu", progress=False, out=tmp_path / variant)
    assert result.condition.shape[0] == {"natural": 3, "flash-no-flash": 6}[variant]
    ranking = json.loads((tmp_path / variant / "ranking.json").read_text())
    assert {row["seed"] for row in ranking} == {0, 1} and [row["rank"] for row in ranking] == [1, 2]
    assert all(math.isfinite(row["render_error"]) for row in ranking)


def test_tensor_photos_and_guidance(model_dirs, photo_path, tmp_path):
    common = dict(variant="colocated", seeds=[3], steps=2, model=str(model_dirs["colocated"]), resolution=SIZE,
                  device="cpu", progress=False)
    from_file = capture(photo_path, **common)
    from_tensor = capture(from_file.inputs[0] * 1.0, **common)
    torch.testing.assert_close(from_tensor.replicates, from_file.replicates)
    torch.manual_seed(1)
    backbone = models.save(models.build("tiny", "unconditional"), tmp_path / "backbone")
    plain = capture(photo_path, guidance_scale=1.0, null_model=str(backbone), **common)
    torch.testing.assert_close(plain.replicates, from_file.replicates)
    guided = capture(photo_path, guidance_scale=3.0, null_model=str(backbone), **common)
    assert torch.isfinite(guided.replicates).all() and not torch.allclose(guided.replicates, plain.replicates)
    with pytest.raises(ValueError, match="must be unconditional"):
        capture(photo_path, guidance_scale=2.0, null_model=str(model_dirs["colocated"]), **common)


def test_fallback_to_an_untrained_model_warns(photo_path, monkeypatch):
    import matview.capture as capture_module

    monkeypatch.setitem(capture_module.DEFAULT_MODELS, "colocated", "no-such-embedded-model")
    with pytest.warns(UserWarning, match="UNTRAINED"):
        result = capture(photo_path, num_seeds=1, steps=1, resolution=SIZE, device="cpu", progress=False)
    assert result.settings["model"] == "untrained small preset"
    messages = []
    capture(photo_path, num_seeds=1, steps=1, resolution=SIZE, device="cpu", progress=False, on_warning=messages.append)
    assert len(messages) == 1 and "UNTRAINED" in messages[0]


def test_errors_are_clear(model_dirs, photo_path, tmp_path, capsys):
    model = model_dirs["colocated"]
    not_an_image = tmp_path / "notes.png"
    not_an_image.write_text("not pixels")
    tiny = tmp_path / "tiny.png"
    write_image(tiny, np.full((8, 8, 3), 0.5, np.float32))
    cases = [
        ([not_an_image], "colocated", "cannot read as an image.*must be an 8/16-bit PNG"),
        ([tiny], "colocated", "8x8 px; need at least 16 px"),
        ([photo_path, photo_path], "colocated", "colocated variant takes 1 photo.*got 2.*--variant flash-no-flash"),
        ([photo_path], "flash-no-flash", "flash-no-flash variant takes 2 photos"),
        ([photo_path], "natural", "model is a 'colocated' model but the capture asks for variant 'natural'"),
    ]
    for photos, variant, message in cases:
        code = run_cli(*photos, "--variant", variant, "--model", model, "--resolution", SIZE, "--quiet",
                       "--device", "cpu", "-o", tmp_path / "out")
        assert code == 1
        assert __import__("re").search(message, capsys.readouterr().err), message
    with pytest.raises(ValueError, match="distinct"):
        capture(photo_path, seeds=[1, 1], model=str(model), resolution=SIZE, device="cpu", progress=False)
    with pytest.raises(ValueError, match="multiple of 8"):
        capture(photo_path, model=str(model), resolution=36, device="cpu", progress=False)
    with pytest.raises(SystemExit):
        run_cli(photo_path, "--seeds", "1,x", "-o", tmp_path / "out")
    assert "--seeds wants comma-separated" in capsys.readouterr().err


def test_render_error_ranks_the_true_material_first():
    truth = smooth_svbrdf(SIZE, seed=3)
    photo = render_colocated(truth, 2.414).clamp(0, 1)
    worse = truth.clone()
    worse[0:3] = (worse[0:3] * 0.6).clamp(0, 1)
    worst = smooth_svbrdf(SIZE, seed=9)
    errors = render_errors(torch.stack([worst, truth, worse]), [photo], "colocated", camera_distance=2.414)
    assert errors[1].item() == pytest.approx(0.0, abs=1e-6)
    assert ranks(errors).tolist()[1] == 1 and errors[0] > errors[1] and errors[2] > errors[1]
    # flash-no-flash: the flash photo is the no-flash ambient plus the colocated flash, at any strength
    ambient = smooth_svbrdf(SIZE, seed=6)[0:3] * 0.3
    flash_photo = (ambient + 0.6 * render_colocated(truth, 2.414, clip=False)).clamp(0, 1)
    renders, _ = capture_lighting_renders(truth[None], [flash_photo, ambient], "flash-no-flash")
    torch.testing.assert_close(renders[0], flash_photo, atol=1e-4, rtol=0)
    fnf = render_errors(torch.stack([worst, truth, worse]), [flash_photo, ambient], "flash-no-flash")
    assert fnf[1].item() == pytest.approx(0.0, abs=1e-3) and fnf[0] > fnf[1] and fnf[2] > fnf[1]
    # a replicate a call (large captures): the same errors; a stack without its replicate axis is refused
    for variant, photos in (("colocated", [photo]), ("flash-no-flash", [flash_photo, ambient])):
        replicates = torch.stack([worst, truth, worse])
        torch.testing.assert_close(render_errors(replicates, photos, variant, max_pixels=1, fit_exposure=True),
                                   render_errors(replicates, photos, variant, fit_exposure=True), atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match=r"\(N, 10, H, W\), got \(10, "):
        render_errors(truth, [photo], "colocated")


def test_natural_render_uses_albedo_under_uniform_light():
    truth = smooth_svbrdf(SIZE, seed=4)
    photo = ((truth[0:3] + truth[3:6]) * 0.7).clamp(0, 1)  # any exposure
    renders, target = capture_lighting_renders(truth[None], [photo], "natural")
    torch.testing.assert_close(renders[0], photo, atol=1e-5, rtol=1e-5)
    flat_normals = truth.clone()
    flat_normals[7:] = torch.tensor([0.0, 0.0, 1.0]).view(3, 1, 1)  # normals are invisible here
    errors = render_errors(torch.stack([truth, flat_normals, smooth_svbrdf(SIZE, seed=5)]), [photo], "natural")
    assert errors[0].item() == pytest.approx(0.0, abs=1e-6) and errors[1].item() == pytest.approx(0.0, abs=1e-6)
    assert errors[2] > 0.01
    with pytest.raises(ValueError, match="unconditional"):
        render_errors(truth[None], [], "unconditional")


def test_ranks():
    assert ranks(torch.tensor([0.3, 0.1, 0.2])).tolist() == [3, 1, 2]
    assert ranks([0.2, 0.2, 0.1]).tolist() == [2, 3, 1]  # ties keep index order
    assert ranks([float("nan"), 0.5]).tolist() == [2, 1]
    assert ranks(torch.tensor([0.3, 0.1])).dtype == torch.int64


def test_auto_precision_is_bf16_where_replicates_stay_independent_of_the_batch(monkeypatch, model_dirs, photo_path):
    """auto: bf16 on CUDA, and on a bf16 CPU where the network runs one replicate a call (every
    capture on a CPU, `runs_per_item`); batched calls stay float32 so replicates do not depend on the batch."""
    from matview.capture import runtime

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert runtime.autocast_dtype("auto", cuda) == torch.bfloat16
    assert runtime.autocast_dtype("fp32", cpu, per_item=True) is None
    assert runtime.autocast_dtype("bf16", cpu) == torch.bfloat16
    for has_bf16 in (True, False):
        monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: has_bf16)
        assert runtime.autocast_dtype("auto", cpu, per_item=True) == (torch.bfloat16 if has_bf16 else None)
        assert runtime.autocast_dtype("auto", cpu, per_item=False) is None
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: True)
    common = dict(variant="colocated", seeds=[3], steps=2, model=str(model_dirs["colocated"]), resolution=SIZE,
                  device="cpu", progress=False)
    assert capture(photo_path, **common).settings["precision"] == "bf16"  # guided (the default)
    assert capture(photo_path, photo_guidance=0.0, **common).settings["precision"] == "bf16"  # plain, per item on a CPU
    assert runtime.runs_per_item(0.0, cpu) and runtime.runs_per_item(1.0, cuda) and not runtime.runs_per_item(0.0, cuda)
