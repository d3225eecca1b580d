"""The suite reads the project's shared data and reference fixtures from ../shared (beside the
repository). Without it the tests that need it would be vacuous, so the run stops at once."""

from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def pytest_sessionstart(session):
    missing = [part for part in ("data/materials", "data/lpips", "data/envmaps", "fixtures/render")
               if not (SHARED / part).is_dir()]
    if missing:
        raise pytest.UsageError(
            f"the tests need the shared data and fixtures in {SHARED} (missing: {', '.join(missing)}); "
            "clone matview beside the project's shared/ folder")


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test (small tensors: threads only add overhead), restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
