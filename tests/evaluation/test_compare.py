"""`matview compare-evals`: the paired comparison of two eval reports."""

from __future__ import annotations

import json

import pytest

from matview.cli import main
from matview.evaluation.compare import compare_reports


def report(scores, seeds=4):
    return {"settings": {"num_seeds": seeds},
            "materials": [{"name": name, "methods": {"render_error": {"lpips_dome": value}, "photo": {"lpips_dome": 0.3}}}
                          for name, value in scores.items()]}


def test_the_paired_difference_counts_only_shared_materials_and_brackets_the_mean():
    baseline = report({"a": 0.40, "b": 0.50, "c": 0.30, "d": 0.45})
    candidate = report({"a": 0.35, "b": 0.48, "c": 0.31, "e": 0.10})
    result = compare_reports(baseline, candidate)
    assert result.names == ["a", "b", "c"]
    assert result.mean == pytest.approx((-0.05 - 0.02 + 0.01) / 3)
    assert result.better == 2
    low, high = result.interval
    assert -0.05 - 1e-9 <= low <= result.mean <= high <= 0.01 + 1e-9
    assert compare_reports(baseline, candidate).interval == result.interval  # a fixed bootstrap seed


def test_reports_of_other_seeds_or_no_shared_material_are_refused():
    with pytest.raises(ValueError, match="seeds"):
        compare_reports(report({"a": 0.4}), report({"a": 0.3}, seeds=10))
    with pytest.raises(ValueError, match="share no"):
        compare_reports(report({"a": 0.4}), report({"b": 0.3}))


def test_the_command_prints_the_table(tmp_path, capsys):
    (tmp_path / "a.json").write_text(json.dumps(report({"m1": 0.4, "m2": 0.5})))
    (tmp_path / "b.json").write_text(json.dumps(report({"m1": 0.3, "m2": 0.45})))
    assert main(["compare-evals", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out
    assert "| m1 | 0.4000 | 0.3000 | -0.1000 |" in out and "lower on 2 of 2" in out
    assert main(["compare-evals", str(tmp_path / "a.json"), str(tmp_path / "a.json"), "--candidate-method", "photo"]) == 0
    assert "| m1 | 0.4000 | 0.3000 |" in capsys.readouterr().out
    (tmp_path / "bad.json").write_text("[1]")
    assert main(["compare-evals", str(tmp_path / "a.json"), str(tmp_path / "bad.json")]) == 1
    assert "bad.json: not a matview eval report" in capsys.readouterr().err


def test_the_seed_noise_compares_the_render_error_picks_of_two_halves_of_the_seeds():
    from matview.evaluation.compare import seed_split_noise

    def material(name, scores):  # (render_error, lpips_dome) per seed
        return {"name": name, "methods": {}, "replicates": [
            {"seed": seed, "render_error": error, "lpips_dome": lpips} for seed, (error, lpips) in enumerate(scores)]}

    report = {"materials": [material("a", [(0.2, 0.40), (0.1, 0.30), (0.3, 0.50), (0.05, 0.35)]),
                            material("b", [(0.1, 0.20), (0.2, 0.90), (0.1, 0.25), (0.3, 0.10)])]}
    noise = seed_split_noise(report)
    # a: picks seed 1 (0.30) and seed 3 (0.35): +0.05; b: seed 0 (0.20) and seed 2 (0.25): +0.05
    assert noise.seeds_per_half == 2 and noise.count == 2
    assert noise.mean == pytest.approx(0.05) and noise.sd == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="at least 2"):
        seed_split_noise({"materials": [material("a", [(0.1, 0.3)])]})
