"""Acceptance on the real chain: simulate -> prepare -> train -> evaluate, against the baselines.

SimpleCNN with the seed's full recipe (trajectory split, input normalisation, ColorJitter 0.2, base
marker) must have a test MSE (summed over axes) at least 10x lower than the `mean` baseline, lower
than `mean` on every axis, and a lower Euclidean error than `werner`; the frame split's test error
must be lower than the trajectory split's. Sized for the CI's 2 CPU cores: many short takes at a
small camera size and a 64x64 network input (the same comparison at 224x224 is `tipsense
reproduce`, whose table the report quotes).
"""

from __future__ import annotations

import json
import time

import pytest

SIZE = (64, 64)
TRAJECTORIES, SECONDS, EPOCHS = 10, 10.0, 12


@pytest.mark.slow
def test_simplecnn_full_recipe_beats_baselines(tmp_path):
    from tipsense.baselines import evaluate_baseline
    from tipsense.evaluate import evaluate_run
    from tipsense.prepare.build import prepare_dataset
    from tipsense.sim.study import simulate_study
    from tipsense.train import train

    t0 = time.perf_counter()
    simulate_study(tmp_path / "study", trajectories=TRAJECTORIES, seconds=SECONDS, marker=True, seed=0,
                   size=(160, 120), progress=False)
    ds = tmp_path / "ds"
    prepare_dataset([tmp_path / "study"], ds, size=SIZE, progress=False)
    t1 = time.perf_counter()
    kw = dict(model="simplecnn", epochs=EPOCHS, patience=EPOCHS, progress=False, device="cpu")
    train(ds, tmp_path / "traj", split="trajectory", jitter=0.2, normalize=True, **kw)
    train(ds, tmp_path / "frame", split="frame", jitter=0.2, normalize=True, **kw)
    t2 = time.perf_counter()
    net = evaluate_run(tmp_path / "traj", report=True)
    frame = evaluate_run(tmp_path / "frame", report=False)
    split = json.loads((tmp_path / "traj" / "split.json").read_text())
    mean = evaluate_baseline("mean", ds, split=split)
    werner = evaluate_baseline("werner", ds, split=split)
    summary = {k: (r["mse_mm2"], r["mse_sum_mm2"], r["euclid_mm"]["mean"])
               for k, r in (("net", net), ("frame", frame), ("mean", mean), ("werner", werner))}
    print(json.dumps(summary), f"data {t1 - t0:.0f} s, training {t2 - t1:.0f} s, rest {time.perf_counter() - t2:.0f} s")
    assert net["n_frames"] == mean["n_frames"] == werner["n_frames"]
    assert net["mse_sum_mm2"] * 10 <= mean["mse_sum_mm2"], summary
    assert all(net["mse_mm2"][a] < mean["mse_mm2"][a] for a in "xyz"), summary
    assert net["euclid_mm"]["mean"] < werner["euclid_mm"]["mean"], summary
    assert frame["mse_sum_mm2"] < net["mse_sum_mm2"], summary
