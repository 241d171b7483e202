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
