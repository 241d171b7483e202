"""Baselines: mean, servo and werner on the same split as training."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_dataset import write_synthetic_dataset

from tipsense import data as D
from tipsense.baselines import evaluate_baseline, fit_predict, grid_features
from tipsense.errors import InputError


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("b") / "ds", trajectories=5, frames=40)


def test_mean_predicts_the_training_mean(ds_path):
    ds = D.open_dataset(ds_path)
    s = D.make_split(ds, "trajectory")
    tr, te = D.split_rows(ds, s, "train"), D.split_rows(ds, s, "test")
    p = fit_predict("mean", ds, tr, te)
    np.testing.assert_allclose(p, np.broadcast_to(ds.targets(tr).mean(0), p.shape), rtol=1e-5)


def test_werner_and_servo_beat_mean(ds_path):
    r = {m: evaluate_baseline(m, ds_path) for m in ("mean", "servo", "werner")}
    assert r["werner"]["mse_sum_mm2"] < r["mean"]["mse_sum_mm2"]
    assert r["servo"]["mse_mm2"]["x"] < r["mean"]["mse_mm2"]["x"]  # x follows the servo in this data
    assert r["werner"]["n_frames"] == r["mean"]["n_frames"]


def test_grid_features_shape_and_centroid():
    img = np.zeros((1, 30, 30, 3), np.uint8)
    img[0, 0:10, 8:10] = 255  # bright column at the right edge of the top-left cell
    f = grid_features(img)
    assert f.shape == (1, 54)
    assert f[0, 2] > 0.3  # centroid x offset of cell (0, 0) points right
    assert f[0, 5] == pytest.approx(0.2)  # bright fraction of that cell
    np.testing.assert_allclose(grid_features(img // 2), f, atol=1e-5)  # lighting gain does not matter


def test_servo_needs_servo_column(tmp_path):
    p = write_synthetic_dataset(tmp_path / "d", trajectories=3, frames=8, servo=False)
    with pytest.raises(InputError, match="servo_deg"):
        evaluate_baseline("servo", p)
