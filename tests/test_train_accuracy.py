"""Acceptance on the real chain: simulate -> prepare -> train -> evaluate, against the baselines.

TipNet (the default) must beat the `mean` baseline by 10x, on every axis, and report orientation.

SimpleCNN with the seed's full recipe (trajectory split, input normalisation, ColorJitter 0.2, base
marker) must have a test MSE (summed over axes) at least 10x lower than the `mean` baseline, as the
geometric mean over two trajectory splits, and at least 5x lower on each; lower than `mean` on every
axis, and a lower Euclidean error than `werner`; the frame split's test error must be lower than
the trajectory split's (after 2 epochs against 5). Two splits, because a split has two test
takes and which two can move the ratio 2-3x (24x and 19x on this study today, TipNet 20x; 8.3x and
22x on an earlier twin).

Sized for the CI's 2 CPU cores: many short takes at a small camera size and a 64x64 network input
(the same comparison at 224x224 is `tipsense reproduce`, whose table the report quotes).
"""

from __future__ import annotations

import json
import math
import time

import pytest

from tipsense.sim.trajectories import sync_sweep_s

SIZE = (64, 64)
# Each take opens with the recording guide's sync sweeps; 8 s of its own programme follow. 5 epochs
# (the seed's recipe has no learning-rate schedule, so they are the first 5 of any longer run).
TRAJECTORIES, SECONDS, EPOCHS = 10, 8.0 + sync_sweep_s(), 5
FRAME_EPOCHS = 2


@pytest.fixture(scope="module")
def study_dataset(tmp_path_factory):
    from tipsense.prepare.build import prepare_dataset
    from tipsense.sim.study import simulate_study

    root = tmp_path_factory.mktemp("accuracy")
    simulate_study(root / "study", trajectories=TRAJECTORIES, seconds=SECONDS, marker=True, seed=0,
                   size=(96, 72), progress=False, workers=None)
    prepare_dataset([root / "study"], root / "ds", size=SIZE, progress=False)
    return root / "ds"


@pytest.mark.slow
def test_simplecnn_full_recipe_beats_baselines(tmp_path, study_dataset):
    from tipsense.learn.baselines import evaluate_baseline
    from tipsense.learn.evaluate import evaluate_run
    from tipsense.learn.train import train
    from tipsense.report.report import evaluate_and_report

    ds = study_dataset
    kw = dict(model="simplecnn", epochs=EPOCHS, patience=EPOCHS, progress=False, device="cpu", jitter=0.2,
              normalize=True)
    ratios, summaries = [], []
    for seed in (0, 1):
        t1 = time.perf_counter()
        train(ds, tmp_path / f"traj{seed}", split="trajectory", seed=seed, **kw)
        t2 = time.perf_counter()
        net = evaluate_and_report(tmp_path / f"traj{seed}", report=seed == 0)
        split = json.loads((tmp_path / f"traj{seed}" / "split.json").read_text())
        mean = evaluate_baseline("mean", ds, split=split)
        werner = evaluate_baseline("werner", ds, split=split)
        summary = {k: (r["mse_mm2"], r["mse_sum_mm2"], r["euclid_mm"]["mean"])
                   for k, r in (("net", net), ("mean", mean), ("werner", werner))}
        summaries.append(summary)
        print(seed, split["test"], json.dumps(summary), f"training {t2 - t1:.0f} s, rest {time.perf_counter() - t2:.0f} s")
        assert net["n_frames"] == mean["n_frames"] == werner["n_frames"]
        assert net["mse_sum_mm2"] * 5 <= mean["mse_sum_mm2"], summary
        assert all(net["mse_mm2"][a] < mean["mse_mm2"][a] for a in "xyz"), summary
        assert net["euclid_mm"]["mean"] < werner["euclid_mm"]["mean"], summary
        ratios.append(mean["mse_sum_mm2"] / net["mse_sum_mm2"])
    assert math.prod(ratios) ** (1 / len(ratios)) >= 10, (ratios, summaries)
    # The frame split sees every take's look in training, an easier task: a third of the epochs
    # makes the comparison stricter, not looser, and saves most of a training.
    train(ds, tmp_path / "frame", split="frame", seed=0, **{**kw, "epochs": FRAME_EPOCHS, "patience": FRAME_EPOCHS})
    frame = evaluate_run(tmp_path / "frame")
    assert frame["mse_sum_mm2"] < summaries[0]["net"][1], (frame["mse_sum_mm2"], summaries[0])


@pytest.mark.slow
def test_tipnet_beats_the_mean_on_every_axis_and_estimates_orientation(tmp_path, study_dataset):
    """The default model on the same real chain: both cameras, the servo angle, its state carried
    over each unseen take, orientation reported."""
    from tipsense.learn.baselines import evaluate_baseline
    from tipsense.learn.train import train
    from tipsense.report.report import evaluate_and_report

    train(study_dataset, tmp_path / "tip", epochs=10, patience=10, vision_first_epochs=12, progress=False,
          device="cpu")
    net = evaluate_and_report(tmp_path / "tip")
    mean = evaluate_baseline("mean", study_dataset, split=json.loads((tmp_path / "tip" / "split.json").read_text()))
    summary = {k: (r["mse_mm2"], r["mse_sum_mm2"]) for k, r in (("tipnet", net), ("mean", mean))}
    print(json.dumps(summary), net.get("orientation_deg"))
    assert net["mse_sum_mm2"] * 10 <= mean["mse_sum_mm2"], summary
    assert all(net["mse_mm2"][a] < mean["mse_mm2"][a] for a in "xyz"), summary
    ori = net["orientation_deg"]
    assert 0 <= ori["median"] <= ori["p95"] < 30, ori
    assert (tmp_path / "tip" / "report.md").is_file()
    # It knows when not to trust a frame: the sync flash flagged, good frames not, sigmas that
    # cover the truth about as often as they say (calibrated on the validation takes).
    v, cov = net["validity"], net["coverage"]
    print(json.dumps({"validity": v, "coverage": cov}))
    assert v["flash_frames"] > 20 and v["flash_flagged"] >= 0.95, v
    assert v["labelled_flagged"] <= 0.01, v
    assert 0.5 <= cov["68"] < cov["95"] <= 1.0, cov
    assert (tmp_path / "tip" / "plots" / "reliability.png").is_file()
    assert "Uncertainty and validity" in (tmp_path / "tip" / "report.md").read_text()
