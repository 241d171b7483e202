"""Baselines on the same splits and metrics as the networks: ``mean`` (the training mean),
``servo`` (tip position from the servo angle alone, k-nearest neighbours) and ``werner`` (Werner
et al. 2020: hand-designed image features over a 3x3 grid into RBF support-vector regression)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import data as D
from .errors import InputError
from .metrics import prediction_metrics

BASELINES = ("mean", "servo", "werner")
# SVR costs O(n²) in memory and time; a few thousand frames already fix its fit.
_WERNER_MAX_TRAIN = 3000


def grid_features(images: np.ndarray, grid: int = 3) -> np.ndarray:
    """Six features per cell of a grid x grid partition of the grey image (Werner et al. 2020 style).

    The grey image is first standardised per image (a non-learned preprocessing that removes the
    global gain of the lighting). Per cell: mean and std of intensity, the intensity-weighted
    centroid offset from the cell centre (x, y, in cell widths), and the fractions of dark
    (< -1 std) and bright (> +1 std) pixels.
    """
    g = images.astype(np.float32).mean(axis=3)  # (n, H, W)
    g = (g - g.mean((1, 2), keepdims=True)) / (g.std((1, 2), keepdims=True) + 1e-6)
    n, h, w = g.shape
    feats = []
    for i in range(grid):
        for j in range(grid):
            c = g[:, i * h // grid:(i + 1) * h // grid, j * w // grid:(j + 1) * w // grid]
            ch, cw = c.shape[1:]
            yy = (np.arange(ch) + 0.5) / ch - 0.5
            xx = (np.arange(cw) + 0.5) / cw - 0.5
            pos = c - c.min((1, 2), keepdims=True)
            mass = pos.sum((1, 2)) + 1e-6
            feats += [c.mean((1, 2)), c.std((1, 2)),
                      (pos.sum(1) * xx).sum(1) / mass, (pos.sum(2) * yy).sum(1) / mass,
                      (c < -1.0).mean((1, 2)), (c > 1.0).mean((1, 2))]
    return np.stack(feats, axis=1)


def _features(ds: D.Dataset, rows: np.ndarray, chunk: int = 256) -> np.ndarray:
    return np.concatenate([grid_features(ds.read_images(rows[i:i + chunk])) for i in range(0, len(rows), chunk)])


def fit_predict(method: str, ds: D.Dataset, train_rows: np.ndarray, test_rows: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """Fit a baseline on the training rows; return (n_test, 3) predictions in mm."""
    y = ds.targets(train_rows).astype(np.float64)
    if method == "mean":
        return np.repeat(y.mean(0, keepdims=True), len(test_rows), axis=0)
    if method == "servo":
        if "servo_deg" not in ds.frames:
            raise InputError(ds.path / "frames.parquet", "the servo baseline needs a servo_deg column (no servo log)")
        from sklearn.neighbors import KNeighborsRegressor

        s = ds.frames["servo_deg"].to_numpy(float)
        ok = np.isfinite(s[train_rows])
        knn = KNeighborsRegressor(n_neighbors=min(15, int(ok.sum()))).fit(s[train_rows][ok, None], y[ok])
        st = np.nan_to_num(s[test_rows], nan=float(np.nanmean(s[train_rows])))
        return knn.predict(st[:, None])
    if method == "werner":
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVR

        tr = np.asarray(train_rows)
        if len(tr) > _WERNER_MAX_TRAIN:
            tr = np.sort(np.random.default_rng(seed).choice(tr, _WERNER_MAX_TRAIN, replace=False))
        y = ds.targets(tr).astype(np.float64)
        xf, xt = _features(ds, tr), _features(ds, np.asarray(test_rows))
        mu, sd = y.mean(0), np.where(y.std(0) > 1e-9, y.std(0), 1.0)
        out = np.empty((len(test_rows), 3))
        for k in range(3):  # one regressor per axis, on standardised features and targets
            reg = make_pipeline(StandardScaler(), SVR(kernel="rbf", C=10.0, epsilon=0.05, gamma="scale"))
            reg.fit(xf, (y[:, k] - mu[k]) / sd[k])
            out[:, k] = reg.predict(xt) * sd[k] + mu[k]
        return out
    raise InputError(None, f"unknown baseline {method!r}; choose one of {', '.join(BASELINES)}")


def evaluate_baseline(method: str, dataset: str | Path, *, split: str | dict = "trajectory", seed: int = 0,
                      camera: str = "cam0", part: str = "test") -> dict[str, Any]:
    """Fit on the training part of the split and return the evaluate object on ``part``.

    ``split`` is a split kind (made exactly as `train` makes it with this seed) or a split.json object.
    """
    ds = D.open_dataset(dataset, camera=camera)
    split_obj = D.make_split(ds, split, seed=seed) if isinstance(split, str) else split
    tr, te = D.split_rows(ds, split_obj, "train"), D.split_rows(ds, split_obj, part)
    for name, rows in (("train", tr), (part, te)):
        if len(rows) == 0:
            raise InputError(ds.path, f"the split's {name} part has no frames in this dataset (is the split from another dataset?)")
    p = fit_predict(method, ds, tr, te, seed=seed)
    df = ds.frames.iloc[te][["trajectory", "x", "y", "z"]].reset_index(drop=True)
    df[["px", "py", "pz"]] = p
    return {"baseline": method, "split_kind": split_obj["kind"], **prediction_metrics(df, split=part)}
