"""Shared test fixtures: the real samples kept in tests/data, a fast single-threaded torch, and each
xdist worker on its own share of the cores (tests/cores.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Every file a test reads lives in the repository: a user's clone has no ../shared beside it.
# New real samples arrive in ../shared/samples/ on the project's machines and are copied here.
DATA = REPO / "tests" / "data"
MOTIVE_SAMPLES = DATA / "motive"


@pytest.fixture(scope="session")
def motive_samples() -> Path:
    if not MOTIVE_SAMPLES.is_dir():
        pytest.fail(f"real Motive samples not found at {MOTIVE_SAMPLES}")
    return MOTIVE_SAMPLES


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    # These machines have 2 cores; tests that each spawn a full thread pool fight and crawl.
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    yield


@pytest.fixture(scope="session")
def tiny_study(tmp_path_factory) -> Path:
    """A 3-session simulated study (~6 s each after the flash, 160x120, marker on, seed 0), made once
    for all workers."""
    from session_cache import built_once

    from tipsense.sim.study import simulate_study

    def simulate(folder: Path) -> None:
        simulate_study(folder / "study", trajectories=3, seconds=6.0, marker=True, seed=0, size=(160, 120),
                       progress=False)

    return built_once(tmp_path_factory, "tiny_study", simulate) / "study"


def pytest_configure(config):
    """Each xdist worker on its own share of the cores, before any test starts a process."""
    from cores import pin_xdist_worker

    pin_xdist_worker()


def pytest_collection_modifyitems(config, items):
    """Files holding slow tests run first: the two xdist workers take files in this order, so the
    long end-to-end files start at once and the many short ones fill in around them, instead of a
    long file starting last and running on alone."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: each file keeps its order
