import pytest
import torch

from matview.core.materials import save_material
from training.configs import CONFIGS
from training.pipeline import TrainingBatches

SIZE = 32


def check_model_space(x0: torch.Tensor) -> None:
    assert x0.dtype == torch.float32 and torch.isfinite(x0).all()
    assert x0[:, :7].min() >= -1 and x0[:, :7].max() <= 1
    assert torch.allclose(x0[:, 7:10].norm(dim=1), torch.ones(1), atol=1e-4)
    assert x0[:, 9].min() > 0


@pytest.mark.parametrize("variant,channels", [("unconditional", None), ("colocated", 6), ("natural", 3), ("flash-no-flash", 6)])
def test_batches_have_the_variant_layout(variant, channels):
    batch = TrainingBatches(size=SIZE, batch_size=2, variant=variant, seed=1).batch_at(0)
    assert batch["x0"].shape == (2, 10, SIZE, SIZE)
    check_model_space(batch["x0"])
    if channels is None:
        assert batch["cond"] is None
    else:
        assert batch["cond"].shape == (2, channels, SIZE, SIZE)
        assert batch["cond"][:, :3].min() >= -1 and batch["cond"][:, :3].max() <= 1


def test_data_order_is_a_function_of_seed_rank_and_step():
    a = TrainingBatches(size=SIZE, batch_size=3, seed=7)
    b = TrainingBatches(size=SIZE, batch_size=3, seed=7)
    assert torch.equal(a.batch_at(4)["x0"], b.batch_at(4)["x0"])
    assert not torch.equal(a.batch_at(4)["x0"], a.batch_at(5)["x0"])
    other_rank = TrainingBatches(size=SIZE, batch_size=3, seed=7, rank=1, world_size=2)
    assert not torch.equal(a.batch_at(4)["x0"], other_rank.batch_at(4)["x0"])
    assert not torch.equal(a.batch_at(4)["x0"], TrainingBatches(size=SIZE, batch_size=3, seed=8).batch_at(4)["x0"])
    samples = a.batch_at(4)["x0"]
    assert not torch.equal(samples[0], samples[1])


def test_iteration_resume_and_workers_give_the_same_stream():
    reference = TrainingBatches(size=SIZE, batch_size=2, seed=3, variant="colocated")
    run = TrainingBatches(size=SIZE, batch_size=2, seed=3, variant="colocated")
    first = [next(run) for _ in range(2)]
    state = run.state_dict()
    resumed = TrainingBatches(size=SIZE, batch_size=2, seed=3, variant="colocated", num_workers=2)
    resumed.load_state_dict(state)
    later = [next(resumed) for _ in range(2)]
    resumed.close()
    for step, batch in enumerate(first + later):
        expected = reference.batch_at(step)
        assert torch.equal(batch["x0"], expected["x0"]) and torch.equal(batch["cond"], expected["cond"]), step
    assert resumed.state_dict()["step"] == 4


def test_resume_refuses_other_settings():
    state = TrainingBatches(size=SIZE, batch_size=2, seed=3).state_dict()
    with pytest.raises(ValueError, match="batch_size"):
        TrainingBatches(size=SIZE, batch_size=4, seed=3).load_state_dict(state)


@pytest.fixture
def red_folder(tmp_path):
    """A folder with one flat, uniformly red material."""
    maps = torch.zeros(10, 64, 64)
    maps[0], maps[3:6], maps[6], maps[9] = 0.8, 0.04, 0.5, 1.0
    save_material(maps, tmp_path / "red")
    return tmp_path


def test_weights_choose_the_sources(red_folder):
    augment = {"roughness_p": 0.0, "mixture_p": 0.0}
    only_folder = TrainingBatches(["procedural", str(red_folder)], weights=[0, 1], size=SIZE, batch_size=4, augment=augment)
    x0 = only_folder.batch_at(0)["x0"]
    assert torch.allclose(x0[:, 0], torch.full_like(x0[:, 0], 0.8 * 2 - 1), atol=0.01)
    only_procedural = TrainingBatches(["procedural", str(red_folder)], weights=[1, 0], size=SIZE, batch_size=4, augment=augment)
    assert (only_procedural.batch_at(0)["x0"][:, 0] - (0.8 * 2 - 1)).abs().mean() > 0.05


def test_accepts_the_training_configs_data_settings(red_folder):
    data = dict(CONFIGS["colocated-small"].data, material_dirs=[str(red_folder)] * 2, resolution=SIZE, num_workers=0)
    batches = TrainingBatches(**dict(data, variant="colocated"), batch_size=2, seed=0, rank=0, world_size=1)
    batch = next(batches)
    assert batch["x0"].shape == (2, 10, SIZE, SIZE) and batch["cond"].shape == (2, 6, SIZE, SIZE)
    assert len(batches.sources) == 3  # procedural + the folder twice


def test_bad_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="unknown variant"):
        TrainingBatches(variant="sketch")
    with pytest.raises(ValueError, match="weights"):
        TrainingBatches(weights=[1, 2])
    with pytest.raises(ValueError, match="rank"):
        TrainingBatches(rank=2, world_size=2)
    with pytest.raises(ValueError, match="size or resolution"):
        TrainingBatches(size=64, resolution=128)
    with pytest.raises(ValueError, match="no materials found"):
        TrainingBatches([str(tmp_path)])


def test_batched_condition_rendering_on_a_device():
    batches = TrainingBatches(size=SIZE, batch_size=2, seed=3, variant="colocated", condition_device="cpu")
    first = next(batches)
    again = batches.batch_at(0)
    assert first["cond"].shape == (2, 6, SIZE, SIZE) and torch.equal(first["cond"], again["cond"])
    per_sample = TrainingBatches(size=SIZE, batch_size=2, seed=3, variant="colocated").batch_at(0)
    assert torch.equal(first["x0"], per_sample["x0"])  # same materials, conditions from another stream
    assert not torch.equal(first["cond"], per_sample["cond"])
