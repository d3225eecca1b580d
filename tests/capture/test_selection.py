"""Issue 17: replicate features, the consensus and learned rankers, leave-one-out evidence."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
import torch

from matview.diffusion import models
from matview.diffusion.denoiser import VDenoiser
from matview.render import render_colocated
from matview.capture.selection import FEATURES, PairwiseRanker, cross_validate, pick, replicate_features
from tests.synthetic_materials import smooth_material

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PHOTO_FILE = Path(__file__).resolve().parents[2] / "matview" / "samples" / "flash.png"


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
    # a replicate (or a band of rows) at a time, as large captures do: the same features, up to rounding
    one_at_a_time = replicate_features(replicates, [photo], "colocated", render_errors=torch.tensor([0.1, 0.2, 0.3]),
                                       denoiser=denoiser, condition=condition, seed=0, max_pixels=32 * 32)
    assert one_at_a_time.keys() == first.keys()
    for name in first:
        assert one_at_a_time[name] == pytest.approx(first[name], rel=1e-5, abs=1e-7), name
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
    subset = cross_validate(materials, features=("render_mse", "highlight_leak"))  # the fixed rankers keep theirs
    assert subset["rankers"]["consensus"] == consensus and subset["features"] == ["render_mse", "highlight_leak"]


def test_capture_ranks_by_the_chosen_ranker(tmp_path, capsys):
    from matview.capture import capture
    from matview.cli import main

    torch.manual_seed(0)
    model = models.save(models.build("tiny", "colocated"), tmp_path / "tiny")
    photo = render_colocated(smooth_material(3), 2.414).clamp(0, 1)
    common = dict(seeds=[0, 1, 2, 3], steps=2, model=str(model), resolution=32, progress=False)
    consensus = capture(photo, ranking="consensus", **common)
    closest = min(range(4), key=lambda i: consensus.features["consensus_distance"][i])
    assert int(consensus.ranks[closest]) == 1 and consensus.settings["ranking"] == "consensus"
    ranker = PairwiseRanker(features=("render_mse",), mean=[0.0], std=[1.0], weights=[-1.0])  # prefers a low MSE
    learned = capture(photo, ranking="learned", ranker=ranker.save(tmp_path / "ranker.json"), **common)
    best = min(range(4), key=lambda i: learned.features["render_mse"][i])
    assert int(learned.ranks[best]) == 1 and learned.settings["ranker"] == str(tmp_path / "ranker.json")
    torch.testing.assert_close(learned.replicates, consensus.replicates)        # ranking never changes sampling
    assert main(["capture", str(PHOTO_FILE), "--ranking", "learned", "-o", str(tmp_path / "out")]) != 0
    assert "--ranking learned needs --ranker RANKER.json" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()                                      # refused before any work


def test_fit_ranker_learns_from_recorded_picks_and_capture_uses_it(tmp_path, capsys):
    from matview.cli import main
    from matview.sessions import SessionDB

    rng = random.Random(2)
    database = tmp_path / "picks.sqlite"
    with SessionDB(database) as db:
        session = db.start_session()
        for table, chosen in synthetic_groups(30, rng):               # the user picks the lowest render_mse
            order = sorted(range(6), key=lambda i: table["render_error"][i])
            rows = [{"seed": i, "render_error": table["render_error"][i], "rank": order.index(i) + 1,
                     "features": {n: table[n][i] for n in FEATURES}} for i in range(6)]
            capture = db.add_capture(session, inputs=[PHOTO_FILE], variant="colocated", model_id="m", steps=20,
                                     camera_distance=2.414, replicates=rows)
            db.record_pick(capture, chosen)
    out = tmp_path / "ranker.json"
    assert main(["session", "fit-ranker", str(database), "-o", str(out)]) == 0
    assert "30 picks" in capsys.readouterr().out
    ranker = PairwiseRanker.load(out)
    assert main(["session", "stats", str(database), "--json", "--ranker", str(out)]) == 0
    stats = json.loads(capsys.readouterr().out)
    agreement = stats["rankers"]                                      # how often each first choice was the pick
    assert agreement["render_error"] == {"agree": round(30 * stats["overall"]["rank1_rate"]), "count": 30}
    assert agreement["learned"]["count"] == 30 and agreement["learned"]["agree"] >= 25  # it learned the user's taste
    assert set(agreement) == {"render_error", "consensus", "learned"}
    assert ranker.provenance["databases"][0]["picks"] == 30 and len(ranker.provenance["databases"][0]["sha256"]) == 64
    assert min(zip(ranker.weights, ranker.features))[1] == "render_mse"
    empty = tmp_path / "empty.sqlite"
    SessionDB(empty).close()
    assert main(["session", "fit-ranker", str(empty), "-o", str(tmp_path / "none.json")]) != 0
    assert "no picks with replicate features" in capsys.readouterr().err
    torch.manual_seed(0)
    model = models.save(models.build("tiny", "colocated"), tmp_path / "tiny")
    assert main(["capture", str(PHOTO_FILE), "--model", str(model), "--num-seeds", "3", "--steps", "1", "--resolution",
                 "32", "--ranking", "learned", "--ranker", str(out), "-o", str(tmp_path / "cap"), "--quiet"]) == 0
    rows = json.loads((tmp_path / "cap" / "ranking.json").read_text())
    scores = ranker.scores({n: [row["features"][n] for row in rows] for n in FEATURES})
    assert [row["rank"] for row in rows] == [1, 2, 3] and scores.tolist() == sorted(scores.tolist(), reverse=True)
