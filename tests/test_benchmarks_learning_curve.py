"""benchmarks/learning_curve.py at a tiny size: each point trains on exactly the takes it names,
every run is judged on the same held-out takes, and the plot lands where it was asked to."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.append(str(REPO / "benchmarks"))  # appended: its script names never shadow a package

from cli_steps import n_train, takes_for_training  # noqa: E402


def test_study_size_for_a_training_count_trains_on_exactly_that_many():
    for wanted in (1, 3, 4, 8, 16, 32):
        takes = takes_for_training(wanted)
        assert n_train(takes) == wanted
        assert all(n_train(smaller) != wanted for smaller in range(3, takes))


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    root = tmp_path_factory.mktemp("curve")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "learning_curve.py"), "--work", str(root / "work"),
                        "--out", str(root / "out"), "--quick", "--seconds", "2", "--counts", "1,2", "--test-takes", "1",
                        "--docs-plot", str(root / "docs" / "learning_curve.png"), "--threads", "1"],
                       capture_output=True, text=True, env=env, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    return root, json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_each_point_trains_on_its_count_and_tests_on_the_held_out_takes(curve):
    root, result = curve
    assert [p["train_takes"] for p in result["points"]] == [1, 2]
    (work,) = (root / "work").iterdir()
    test_takes = set(pd.read_parquet(work / "test-dataset" / "frames.parquet", columns=["trajectory"])["trajectory"])
    assert len(test_takes) == 1
    for p in result["points"]:
        for model in ("default", "simplecnn"):
            split = json.loads((work / f"run-{p['train_takes']}-{model}" / "split.json").read_text())
            assert len(split["train"]) == p["train_takes"]
            assert test_takes.isdisjoint(split["train"] + split["val"] + split["test"])
            evaluated = json.loads((work / f"evaluate-{p['train_takes']}-{model}.json").read_text())
            assert evaluated["result"]["split"] == "all"
            assert p["mse_sum_mm2"][model] == pytest.approx(evaluated["result"]["mse_sum_mm2"])
        assert p["mse_sum_mm2"]["mean"] > 0


@pytest.mark.slow
def test_plot_is_written_to_out_and_to_the_docs_path(curve):
    root, result = curve
    png = (root / "out" / "learning_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (root / "docs" / "learning_curve.png").read_bytes() == png
    assert "| 2 (4) |" in (root / "out" / "learning_curve.md").read_text()
