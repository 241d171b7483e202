"""Shared test fixtures: where ../shared lives, and a fast single-threaded torch."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("TIPSENSE_SHARED", REPO.parent / "shared"))
MOTIVE_SAMPLES = SHARED / "samples" / "motive"


@pytest.fixture(scope="session")
def motive_samples() -> Path:
    if not MOTIVE_SAMPLES.is_dir():
        pytest.fail(f"real Motive samples not found at {MOTIVE_SAMPLES} (set TIPSENSE_SHARED)")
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
    """A 3-session simulated study (~6 s each after the flash, 160x120, marker on, seed 0)."""
    from tipsense.sim.study import simulate_study

    out = tmp_path_factory.mktemp("sim") / "study"
    simulate_study(out, trajectories=3, seconds=6.0, marker=True, seed=0, size=(160, 120), progress=False)
    return out
