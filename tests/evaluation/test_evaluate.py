"""matview eval: metrics checked analytically, and the whole harness on two tiny materials."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from matview.evaluation import evaluate
from matview.cli import main
from matview.core.io import MaterialError, write_image
from matview.capture.lpips import lpips_distance
from matview.capture.selection import FEATURES
from matview.core.materials import save_material
from matview.render import DOME_RADIUS, colocated, dome_lights, render, render_colocated
from tests.synthetic_materials import smooth_material

SIZE = 32
SHARED_ENVMAPS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "envmaps"


def flat(size: int = SIZE) -> torch.Tensor:
    maps = torch.zeros(10, size, size)
    maps[0:3], maps[3:6], maps[6], maps[9] = 0.5, 0.04, 0.5, 1.0
    return maps


def test_map_errors_analytic():
    reference = flat()
    estimate = reference.clone()
    estimate[0:3] += 0.1
    estimate[3] += 0.3  # one of the three specular channels
    estimate[6] = 0.2
    angle = math.radians(30)
    estimate[7:10] = torch.tensor([math.sin(angle), 0.0, math.cos(angle)]).view(3, 1, 1)
    errors = evaluate.map_errors(reference, estimate[None])
    assert errors["rmse_diffuse"].item() == pytest.approx(0.1, abs=1e-6)
    assert errors["rmse_specular"].item() == pytest.approx(math.sqrt(0.09 / 3), abs=1e-6)
    assert errors["rmse_roughness"].item() == pytest.approx(0.3, abs=1e-6)
    # normals are compared on their encoding n·0.5+0.5, like the reference's score.py
    assert errors["rmse_normals"].item() == pytest.approx(0.5 * math.sqrt((2 - 2 * math.cos(angle)) / 3), abs=1e-6)
    assert errors["normal_angle_deg"].item() == pytest.approx(30.0, abs=1e-3)
    same = evaluate.map_errors(reference, reference[None])
    assert all(value.item() == pytest.approx(0.0, abs=1e-4) for value in same.values())
    with pytest.raises(ValueError, match="differ"):
        evaluate.map_errors(reference, flat(16)[None])


@pytest.mark.parametrize("gamma", [1.0, 2.2])
def test_dome_scorer_equals_lpips_per_light(gamma):
    reference, candidate = smooth_material(1), smooth_material(2)
    scorer = evaluate.DomeScorer(reference, num_lights=8, gamma=gamma, chunk=3)
    lights, camera = dome_lights(8), colocated(DOME_RADIUS)
    expected = lpips_distance(render(candidate[None], lights, camera).pow(1 / gamma),
                              render(reference[None], lights, camera).pow(1 / gamma)).mean()
    scores = scorer(torch.stack([candidate, reference]))
    assert scores[0].item() == pytest.approx(expected.item(), rel=1e-4)
    assert scores[1].item() == pytest.approx(0.0, abs=1e-6)


def test_gl_dome_scorer_equals_torch():
    reference, candidate = smooth_material(4), smooth_material(5)
    renderer, name = evaluate.open_dome_renderer("gl", SIZE)
    try:
        assert name == "gl"
        with_gl = evaluate.DomeScorer(reference, num_lights=8, renderer=renderer)(candidate[None])
    finally:
        renderer.close()
    with_torch = evaluate.DomeScorer(reference, num_lights=8)(candidate[None])
    assert with_gl.item() == pytest.approx(with_torch.item(), abs=2e-3)
    assert evaluate.open_dome_renderer("torch", SIZE) == (None, "torch")
    with pytest.raises(ValueError, match="auto, gl or torch"):
        evaluate.open_dome_renderer("vulkan", SIZE)


def test_input_lpips_is_zero_for_the_material_that_made_the_photo():
    material = smooth_material(3)
    photo = render_colocated(material, 2.414)
    errors = evaluate.input_lpips(torch.stack([material, flat()]), [photo], "colocated", camera_distance=2.414)
    assert errors[0].item() == pytest.approx(0.0, abs=1e-6)
    assert errors[1].item() > 0.01


def test_parse_baselines_and_settings_errors(tmp_path):
    assert evaluate.parse_baselines("all") == evaluate.BASELINES
    assert evaluate.parse_baselines("optimise,first-step") == ("first_step", "optimise")
    assert evaluate.parse_baselines("none") == ()
    with pytest.raises(ValueError, match="unknown baselines"):
        evaluate.parse_baselines("flat,magic")
    with pytest.raises(ValueError, match="num_seeds"):
        evaluate.EvalSettings(num_seeds=0)
    with pytest.raises(ValueError, match="conditional"):
        evaluate.EvalSettings(variant="unconditional")
    with pytest.raises(MaterialError, match="no material folders"):
        evaluate.find_materials(tmp_path)
    with pytest.raises(ValueError, match="envmap"):
        evaluate.render_inputs(flat(), "natural", camera_distance=2.414)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two tiny materials (one with a real-photo stand-in) and a tiny untrained model."""
    from matview.diffusion import models

    root = tmp_path_factory.mktemp("eval")
    for index in range(2):
        save_material(smooth_material(10 + index), root / "data" / f"mat{index}")
    photo = render_colocated(smooth_material(20), 2.414).clamp(0, 1).pow(1 / 2.2)  # not mat1's own render
    (root / "data" / "mat1" / "photos").mkdir()
    write_image(root / "data" / "mat1" / "photos" / "00.png", photo.permute(1, 2, 0))
    (root / "data" / "notes").mkdir()  # not a material: skipped
    torch.manual_seed(0)
    model = models.save(models.build("tiny", "colocated"), root / "tiny")
    return root, model


@pytest.fixture(scope="module")
def cli_report(dataset):
    root, model = dataset
    out = root / "report.json"
    code = main(["eval", str(root / "data"), "--variant", "colocated", "--num-seeds", "2", "--steps", "2",
                 "--model", str(model), "--size", str(SIZE), "--dome-lights", "4", "--optimise-steps", "5",
                 "--baselines", "all", "-o", str(out)])
    assert code == 0
    return root, model, out


def test_eval_report_structure_and_selections(cli_report):
    root, _, out = cli_report
    report = json.loads(out.read_text())
    assert report["complete"] is True
    assert report["model"] == str(root / "tiny")
    assert [m["name"] for m in report["materials"]] == ["mat0", "mat1"]
    assert [m["input"] for m in report["materials"]] == ["rendered", "photo"]
    assert report["inputs"] == {"photo": 1, "rendered": 1}
    for material in report["materials"]:
        replicates = material["replicates"]
        assert [r["seed"] for r in replicates] == [0, 1]
        assert sorted(r["rank"] for r in replicates) == [1, 2]
        methods = material["methods"]
        assert set(methods) == set(evaluate.SELECTIONS) | set(evaluate.BASELINES) | {"reference"}
        for name, metrics in methods.items():
            for metric in evaluate.METRICS:
                assert math.isfinite(metrics[metric]) and metrics[metric] >= 0, (name, metric)
        assert methods["fixed_seed"]["seed"] == 0
        assert methods["fixed_seed"]["lpips_dome"] == replicates[0]["lpips_dome"]
        ranked_first = next(r for r in replicates if r["rank"] == 1)
        assert methods["render_error"]["seed"] == ranked_first["seed"]
        assert methods["oracle"]["lpips_dome"] == min(r["lpips_dome"] for r in replicates)
        for metric in evaluate.METRICS:
            mean = sum(r[metric] for r in replicates) / len(replicates)
            assert methods["replicate_mean"][metric] == pytest.approx(mean)
        reference = methods["reference"]
        assert reference["lpips_dome"] == pytest.approx(0.0, abs=1e-6)
        assert reference["rmse_diffuse"] == pytest.approx(0.0, abs=1e-6)
        assert methods["optimise"]["render_loss_end"] < methods["optimise"]["render_loss_start"]
    rendered, photographed = report["materials"]
    assert rendered["methods"]["reference"]["lpips_input"] == pytest.approx(0.0, abs=1e-6)
    assert photographed["methods"]["reference"]["lpips_input"] > 0.01  # the photo came from another material
    for name, metrics in report["aggregate"].items():
        assert metrics["count"] == 2
        mean = sum(m["methods"][name]["lpips_dome"] for m in report["materials"]) / 2
        assert metrics["lpips_dome"] == pytest.approx(mean)
    table = out.with_suffix(".md").read_text()
    assert "Model: " + str(root / "tiny") in table and "| model, render-error selection |" in table
    aggregate_table, selection_table = table.split("Selection, leave-one-material-out")
    assert aggregate_table.count("\n| ") == 1 + len(report["aggregate"])
    assert selection_table.count("\n| ") == 1 + 4                    # render_error, consensus, learned, oracle
    selection = report["selection"]                                  # issue 17: the rankers' evidence
    assert all(fold["held_out"] not in fold["trained_on"] for fold in selection["folds"])
    assert selection["rankers"]["oracle"]["lpips_dome"] == pytest.approx(
        sum(m["methods"]["oracle"]["lpips_dome"] for m in report["materials"]) / 2)
    assert selection["rankers"]["render_error"]["lpips_dome"] == pytest.approx(report["aggregate"]["render_error"]["lpips_dome"])
    for material in report["materials"]:
        assert all(set(r["features"]) == set(FEATURES) for r in material["replicates"])
        closest = min(material["replicates"], key=lambda r: r["features"]["consensus_distance"])
        assert material["methods"]["consensus"]["seed"] == closest["seed"]
    figures = root / "report-figures"
    assert (figures / "bars.png").stat().st_size > 0
    from matview.core.io import read_image

    grid = read_image(figures / "mat1-grid.png")
    assert grid.shape == (3 * SIZE + 2 * 4, 4 * SIZE + 3 * 4, 3)  # rows: 3 lights; columns: input, reference, 2 replicates


def test_first_step_baseline_is_the_first_x0_estimate(cli_report):
    """The first-step baseline scores exactly the denoiser's x0 estimate at the first step for seed 0
    (computed as the eval's capture computes it: one replicate a call, at `--precision auto`'s choice)."""
    from matview.diffusion import models
    from matview.capture import capture
    from matview.capture.runtime import _AutocastModel, autocast_dtype, runs_per_item
    from matview.capture.conditions import build_condition
    from matview.diffusion.denoiser import VDenoiser
    from matview.diffusion.samplers import SeedNoise
    from matview.diffusion.schedule import sampler_sigmas
    from matview.core.maps import from_model_space
    from matview.core.materials import load_material

    root, model_path, out = cli_report
    report = json.loads(out.read_text())
    model = models.load(model_path)
    reference = load_material(root / "data" / "mat0", SIZE).tensor
    photo = render_colocated(reference, 2.414).clamp(0, 1)
    sigmas = sampler_sigmas(model, 2)
    x = SeedNoise([0])((10, SIZE, SIZE)) * sigmas[0].item()
    cond = build_condition("colocated", [photo])[None]
    cpu = torch.device("cpu")
    per_item = runs_per_item(0.0, cpu)  # the eval samples without photo guidance
    network = _AutocastModel(model, cpu, autocast_dtype("auto", cpu, per_item=per_item), per_item=per_item)
    with torch.no_grad():
        x0 = from_model_space(VDenoiser.for_model(network, model.schedule)(x, sigmas[:1], cond))
    scores = evaluate.score(reference, x0, [photo], "colocated", camera_distance=2.414,
                            dome=evaluate.DomeScorer(reference, num_lights=4))[0]
    recorded = report["materials"][0]["methods"]["first_step"]
    for metric in evaluate.METRICS:
        assert recorded[metric] == pytest.approx(scores[metric], rel=1e-3, abs=1e-5), metric
    final = capture(photo, seeds=[0], steps=2, model=model, resolution=SIZE, progress=False).replicates
    assert not torch.allclose(final, x0, atol=1e-3), "the first-step estimate is not the final sample"


def test_eval_rejects_a_json_less_output_and_missing_dataset(dataset, tmp_path, capsys):
    root, model = dataset
    assert main(["eval", str(root / "data"), "--variant", "colocated", "-o", str(tmp_path / "report.txt")]) == 1
    assert "REPORT.json" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nothing"), "--variant", "colocated", "--model", str(model),
                 "-o", str(tmp_path / "r.json")]) == 1
    assert "not a folder" in capsys.readouterr().err


def test_photo_guided_eval_records_and_names_its_settings(cli_report, tmp_path):
    root, model, plain_out = cli_report
    out = tmp_path / "guided.json"
    code = main(["eval", str(root / "data"), "--variant", "colocated", "--num-seeds", "1", "--steps", "2",
                 "--model", str(model), "--size", str(SIZE), "--dome-lights", "2", "--baselines", "optimise",
                 "--optimise-steps", "3", "--optimise-smoothness", "0.5", "--photo-guidance", "1",
                 "--photo-guidance-iterations", "6", "--no-figures", "-o", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert report["settings"]["photo_guidance"] == 1.0 and report["settings"]["optimise_smoothness"] == 0.5
    assert report["settings"]["photo_guidance_iterations"] == 6
    assert ", photo guidance 1 (6 iterations);" in out.with_suffix(".md").read_text()
    # the untrained model's replicates are noise; guided, they re-render close to the input
    plain = json.loads(plain_out.read_text())
    guided_input = report["aggregate"]["render_error"]["lpips_input"]
    assert guided_input < plain["aggregate"]["render_error"]["lpips_input"]


@pytest.mark.parametrize("variant", ["natural", "flash-no-flash"])
def test_eval_of_the_environment_lit_variants_end_to_end(dataset, tmp_path, variant):
    """Inputs rendered from the references under a bundled environment map (and the flash):
    the model and the naive baselines are scored like the colocated ones."""
    from matview.diffusion import models

    root, _ = dataset
    torch.manual_seed(0)
    model = models.save(models.build("tiny", variant), tmp_path / "tiny")
    envmap = SHARED_ENVMAPS / "pmndrs" / "apartment.exr"
    out = tmp_path / "report.json"
    code = main(["eval", str(root / "data"), "--variant", variant, "--num-seeds", "2", "--steps", "2",
                 "--model", str(model), "--size", str(SIZE), "--dome-lights", "4", "--baselines", "flat,photo",
                 "--envmap", str(envmap), "-o", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert report["settings"]["variant"] == variant
    assert [m["input"] for m in report["materials"]] == ["rendered", "rendered"]  # real photos are colocated only
    for name in ("render_error", "flat", "photo"):
        assert report["aggregate"][name]["count"] == 2
        assert 0 < report["aggregate"][name]["lpips_dome"] < 1
    for material in report["materials"]:
        # input LPIPS re-renders under the capture lighting's stand-in (natural: uniform light),
        # so the reference maps score near zero, below the untrained model
        reference, model = material["methods"]["reference"], material["methods"]["render_error"]
        assert reference["lpips_input"] < min(0.02, model["lpips_input"])


def test_a_larger_capture_is_scored_at_the_eval_size(dataset, tmp_path):
    root, model = dataset
    out = tmp_path / "large.json"
    code = main(["eval", str(root / "data"), "--variant", "colocated", "--num-seeds", "1", "--steps", "2",
                 "--model", str(model), "--size", str(SIZE), "--capture-size", str(2 * SIZE), "--dome-lights", "2",
                 "--baselines", "first-step", "--no-figures", "-o", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert report["settings"]["capture_size"] == 2 * SIZE and report["settings"]["size"] == SIZE
    assert f"at {SIZE}² (captured at {2 * SIZE}², area-averaged to {SIZE}²)" in out.with_suffix(".md").read_text()
    for material in report["materials"]:
        assert math.isfinite(material["methods"]["render_error"]["lpips_dome"])
        assert math.isfinite(material["methods"]["first_step"]["lpips_dome"])


def test_downsampled_maps_average_and_keep_unit_normals():
    maps = torch.rand(2, 10, 8, 8)
    maps[:, 7:10] = torch.nn.functional.normalize(maps[:, 7:10] + torch.tensor([0, 0, 1.0]).view(1, 3, 1, 1), dim=1)
    small = evaluate.downsampled(maps, 4)
    assert small.shape == (2, 10, 4, 4)
    torch.testing.assert_close(small[:, :7], maps[:, :7].unflatten(-1, (4, 2)).unflatten(-3, (4, 2)).mean((-3, -1)))
    torch.testing.assert_close(small[:, 7:10].norm(dim=1), torch.ones(2, 4, 4))
    assert evaluate.downsampled(maps, 8) is maps


def test_rerunning_an_eval_resumes_it_and_other_settings_start_afresh(dataset, tmp_path, capsys):
    root, model = dataset
    out = tmp_path / "resumed.json"
    command = ["eval", str(root / "data"), "--variant", "colocated", "--num-seeds", "1", "--steps", "2",
               "--model", str(model), "--size", str(SIZE), "--dome-lights", "2", "--baselines", "none",
               "--no-figures", "-o", str(out)]
    assert main(command + ["--limit", "1"]) == 0
    first = json.loads(out.read_text())["materials"]
    assert [m["name"] for m in first] == ["mat0"]
    capsys.readouterr()
    assert main(command) == 0  # the interrupted (shorter) run, extended: mat0 is not computed again
    assert "1 of 2 materials already scored" in capsys.readouterr().err
    report = json.loads(out.read_text())
    assert report["complete"] and [m["name"] for m in report["materials"]] == ["mat0", "mat1"]
    assert report["materials"][0] == first[0]  # its timing too: the very entry, not a recomputation
    assert report["aggregate_count"] == 2
    assert main(command[:7] + ["3"] + command[8:]) == 0  # 3 steps: a different eval, not a resumption
    assert "already scored" not in capsys.readouterr().err
    again = json.loads(out.read_text())
    assert again["settings"]["steps"] == 3 and again["materials"][0]["seconds"] != first[0]["seconds"]
