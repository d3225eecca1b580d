"""Issue 17: replicate features, the consensus and learned rankers, leave-one-out evidence."""

from __future__ import annotations

import json
import random

import pytest
import torch

from matview.diffusion import models
from matview.diffusion.denoiser import VDenoiser
from matview.render import render_colocated
from matview.capture.selection import FEATURES, PairwiseRanker, cross_validate, pick, replicate_features
from synthetic_materials import smooth_material

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_features_are_deterministic_per_seed_and_name_every_feature():
    torch.manual_seed(0)
    replicates = torch.stack([smooth_material(s) for s in range(3)])
    photo = render_colocated(replicates[0], 2.414).clamp(0, 1)
    network = models.build("tiny", "colocated").eval()
    denoiser = VDenoiser.for_model(network, network.schedule)
    condition = torch.randn(6, 32, 32)

    def features(seed):
        return replicate_features(replicates, [photo], "colocated", render_errors=torch.tensor([0.1, 0.2, 0.3]),
                                  denoiser=denoiser, condition=condition, seed=seed)

    first = features(0)
    assert first == features(0) and first["denoise_change"] != features(1)["denoise_change"]
    assert set(first) == set(FEATURES) and all(len(values) == 3 for values in first.values())
    assert first["render_mse"][0] < min(first["render_mse"][1:])     # replicate 0 made the photo


def test_the_consensus_pick_of_three_where_two_agree_is_one_of_the_two():
    a = smooth_material(1)
    replicates = torch.stack([smooth_material(7), a, a * 0.98 + 0.01])
    features = replicate_features(replicates, [torch.rand(3, 32, 32)], "colocated", render_errors=torch.zeros(3))
    assert pick(features, "consensus") in (1, 2)


def synthetic_groups(count, rng):
    """Captures of 6 replicates whose pick has the lowest render_mse; other features are noise."""
    groups = []
    for _ in range(count):
        table = {name: [rng.gauss(0, 1) for _ in range(6)] for name in FEATURES}
        groups.append((table, min(range(6), key=lambda i: table["render_mse"][i])))
    return groups


def test_the_learned_ranker_recovers_a_known_preference_and_round_trips(tmp_path):
    rng = random.Random(0)
    ranker = PairwiseRanker.fit(synthetic_groups(40, rng))
    weights = dict(zip(ranker.features, ranker.weights))
    assert weights["render_mse"] < 0 and abs(weights["render_mse"]) == max(abs(w) for w in weights.values())
    held_out = synthetic_groups(50, rng)
    assert sum(pick(table, "learned", ranker) == chosen for table, chosen in held_out) >= 40  # 46 measured
    loaded = PairwiseRanker.load(ranker.save(tmp_path / "ranker.json"))
    assert loaded == ranker and json.loads((tmp_path / "ranker.json").read_text())["format"] == "matview-ranker"
    (tmp_path / "bad.json").write_text('{"format": "matview-ranker", "features": ["a"], "mean": [0], "std": [0], "weights": [1]}')
    with pytest.raises(ValueError, match="bad.json: a ranker's 'std' values must be positive"):
        PairwiseRanker.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="needs a fitted PairwiseRanker"):
        pick(held_out[0][0], "learned")


def test_leave_one_out_never_trains_on_the_held_out_material():
    rng = random.Random(1)
    materials = []
    for index, (table, _) in enumerate(synthetic_groups(30, rng)):
        replicates = [{"lpips_dome": table["render_mse"][i] + 1.0, "features": {n: table[n][i] for n in FEATURES}}
                      for i in range(6)]
        materials.append({"name": f"m{index}", "replicates": replicates})
    result = cross_validate(materials)
    assert [fold["held_out"] for fold in result["folds"]] == [f"m{i}" for i in range(30)]
    assert all(fold["held_out"] not in fold["trained_on"] and len(fold["trained_on"]) == 29 for fold in result["folds"])
    learned, consensus = result["rankers"]["learned"], result["rankers"]["consensus"]
    assert learned["oracle_hits"] >= 22 > consensus["oracle_hits"]   # learnable from the other materials
    assert learned["gap_closed"] > 0.5
