"""benchmarks/accuracy.py at a tiny size: the whole chain through the CLI, its figures consistent
with the CLI's own JSON, its report, and a rerun that resumes instead of starting over."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = ["--quick", "--takes", "4", "--seconds", "2", "--threads", "1"]


def bench(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / "accuracy.py"), *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=REPO)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("accuracy")
    p = bench("--work", root / "work", "--out", root / "out", "--studies", "mixed-0", *TINY)
    assert p.returncode == 0, p.stderr[-3000:]
    return root, p


def study_folder(root: Path) -> Path:
    (size,) = (root / "work").iterdir()
    return size / "mixed-0"


@pytest.mark.slow
def test_every_model_is_judged_on_the_same_test_takes(first_run):
    root, p = first_run
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    study = summary["studies"]["mixed-0"]
    assert set(study["models"]) == {"default", "default-scratch", "simplecnn", "servo-history", "mean"}
    n_frames = {m["n_frames"] for m in study["models"].values()}
    assert min(n_frames) > 0
    assert study["takes"]["test"] == len(study["test_takes"]) >= 1
    for m in study["models"].values():
        assert m["mse_sum_mm2"] == pytest.approx(sum(m["mse_mm2"].values()))
        assert set(m["by_take"]) == set(study["test_takes"])
    # The default is TipNet: it reports orientation and intervals; the seed's network does neither.
    assert study["models"]["default"]["orientation_deg"] is not None
    assert 0 <= study["models"]["default"]["coverage"]["95"] <= 1
    assert study["models"]["simplecnn"]["coverage"] is None
    assert "under_reach" in study["models"]["simplecnn"]
    # the default starts from the shipped image path, default-scratch from a random one, and that is all
    # that sets them apart
    folder = study_folder(root)
    default, scratch = (json.loads((folder / f"run-{m}" / "model.json").read_text())
                        for m in ("default", "default-scratch"))
    assert default["image_path_init"]["parts"] and "image_path_init" not in scratch
    assert {k for k in default["recipe"] if default["recipe"][k] != scratch["recipe"][k]} == {"image_path_init"}


@pytest.mark.slow
def test_ratios_and_geometric_mean_come_from_the_clis_figures(first_run):
    root, p = first_run
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    folder = study_folder(root)
    read = lambda name: json.loads((folder / name).read_text())["result"]["mse_sum_mm2"]  # noqa: E731
    ratio = read("evaluate-default.json") / read("evaluate-simplecnn.json")
    assert summary["studies"]["mixed-0"]["ratios"]["default/simplecnn"] == pytest.approx(ratio)
    assert summary["geomean"]["default/simplecnn"] == pytest.approx(ratio)  # one study: its own ratio
    assert math.isfinite(summary["geomean"]["default/servo-history"])
    assert math.isfinite(summary["geomean"]["default/default-scratch"])


@pytest.mark.slow
def test_report_and_plot_are_written(first_run):
    root, p = first_run
    md = (root / "out" / "accuracy.md").read_text()
    assert "| mixed-0 |" in md and "geometric mean" in md and "SimpleCNN" in md
    png = (root / "out" / "accuracy.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_rerun_resumes_and_an_interrupted_step_is_redone(first_run):
    root, first = first_run
    args = ["--work", root / "work", "--out", root / "out2", "--studies", "mixed-0", *TINY]
    again = bench(*args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "train default ..." not in again.stderr and "done earlier" in again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1])["studies"] == \
        json.loads(first.stdout.strip().splitlines()[-1])["studies"]
    # A training that stopped half-way leaves its folder without a record: it is trained again,
    # and what was computed from it is computed again; the default's steps are kept.
    (study_folder(root) / "run-simplecnn.done.json").unlink()
    resumed = bench(*args)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "train simplecnn ..." in resumed.stderr and "evaluate simplecnn ..." in resumed.stderr
    assert "under-reach simplecnn ..." in resumed.stderr
    assert "train default ..." not in resumed.stderr and "evaluate default ..." not in resumed.stderr


def test_unknown_study_is_refused_naming_it(tmp_path):
    p = bench("--work", tmp_path / "w", "--out", tmp_path / "o", "--studies", "mixed-0,nosuch", *TINY)
    assert p.returncode == 2 and "nosuch" in p.stderr and "mixed-0" in p.stderr
    assert not (tmp_path / "w").exists()


def test_a_failing_step_stops_with_the_clis_own_message_and_records_nothing(tmp_path):
    p = bench("--work", tmp_path / "w", "--out", tmp_path / "o", "--studies", "free", "--quick", "--takes", "3",
              "--size", "0x0", "--threads", "1")
    assert p.returncode == 1
    assert "free: simulate failed" in p.stderr and "16x16" in p.stderr  # the CLI's reason, passed on
    assert not list((tmp_path / "w").rglob("*.done.json")) and not (tmp_path / "o").exists()
