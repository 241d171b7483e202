"""Error figures for tip position estimates: per-axis MSE (mm², the seed's figure) and RMSE (mm),
and the Euclidean error's mean, median and 95th percentile — overall, per trajectory and per
recording condition."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

AXES = ("x", "y", "z")


def position_metrics(true: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    """Metrics of (n, 3) predictions against (n, 3) truth, both in mm."""
    true = np.asarray(true, np.float64)
    pred = np.asarray(pred, np.float64)
    err = pred - true
    mse = np.mean(np.square(err), axis=0)
    euclid = np.linalg.norm(err, axis=1)
    return {
        "n_frames": int(len(true)),
        "mse_mm2": {a: float(v) for a, v in zip(AXES, mse)},
        "rmse_mm": {a: float(v) for a, v in zip(AXES, np.sqrt(mse))},
        "mse_sum_mm2": float(mse.sum()),
        "euclid_mm": {
            "mean": float(euclid.mean()),
            "median": float(np.median(euclid)),
            "p95": float(np.percentile(euclid, 95)),
        },
    }


def prediction_metrics(pred: pd.DataFrame, *, split: str = "test") -> dict[str, Any]:
    """The `evaluate --json` object from a predict_dataset() frame (columns x..z and px..pz)."""
    true_cols, pred_cols = list(AXES), [f"p{a}" for a in AXES]
    out = {"split": split, **position_metrics(pred[true_cols].to_numpy(), pred[pred_cols].to_numpy())}
    out["per_trajectory"] = {
        str(tid): position_metrics(g[true_cols].to_numpy(), g[pred_cols].to_numpy())
        for tid, g in pred.groupby("trajectory", sort=True)
    }
    by_condition = condition_metrics(pred)
    if by_condition is not None:
        out["by_condition"] = by_condition
    return out


UNKNOWN_CONDITION = "unknown"


def condition_labels(frames: pd.DataFrame) -> pd.Series | None:
    """The recording condition of each row (``free``, ``contact``, ...), with a take whose session
    named none reported as ``unknown``; None when the data has no ``condition`` column at all."""
    if "condition" not in frames:
        return None
    c = frames["condition"].fillna("").astype(str).str.strip()
    return c.where(c != "", UNKNOWN_CONDITION)


def condition_metrics(pred: pd.DataFrame) -> dict[str, dict[str, Any]] | None:
    """``{condition: {n_frames, mse_mm2, rmse_mm, mse_sum_mm2, euclid_mm}}`` of a prediction frame
    (columns x..z, px..pz and ``condition``), conditions in name order; None without the column."""
    labels = condition_labels(pred)
    if labels is None:
        return None
    true_cols, pred_cols = list(AXES), [f"p{a}" for a in AXES]
    return {
        str(cond): position_metrics(g[true_cols].to_numpy(), g[pred_cols].to_numpy())
        for cond, g in pred.groupby(labels.to_numpy(), sort=True)
    }
