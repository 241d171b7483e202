"""Evaluation of a model run: predictions on a split of a dataset, the error figures of
``tipsense.metrics``, and (optionally) ``report.md`` + ``plots/`` written into the run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from . import data as D
from .errors import InputError
from .metrics import prediction_metrics
from .models import load_model
from .train import model_inputs

PARTS = ("train", "val", "test", "all")


def bend_deg(frames: pd.DataFrame) -> np.ndarray:
    """Signed bend of the finger (deg, + toward +x): the tilt of the tip's z axis from the base's,
    or, where the labels carry no orientation, the direction of the tip from the base, atan2(x, z)."""
    if all(c in frames for c in ("qx", "qy", "qz", "qw")):
        from scipy.spatial.transform import Rotation

        q = frames[["qx", "qy", "qz", "qw"]].to_numpy(float)
        ok = np.isfinite(q).all(1) & (np.linalg.norm(q, axis=1) > 0)
        tilt = np.full(len(q), np.nan)
        if ok.any():
            zax = Rotation.from_quat(q[ok]).apply([0.0, 0.0, 1.0])
            tilt[ok] = np.degrees(np.arctan2(np.hypot(zax[:, 0], zax[:, 1]), zax[:, 2])) * np.sign(zax[:, 0])
        if np.nanmax(np.abs(tilt), initial=0.0) > 1e-3:
            return tilt
    return np.degrees(np.arctan2(frames["x"].to_numpy(float), frames["z"].to_numpy(float)))


def predict_dataset(run: str | Path, data: str | Path | None = None, *, split: str = "test",
                    batch_size: int = 64, device: str = "cpu") -> pd.DataFrame:
    """Predict every frame of one part of the run's split (or ``all`` frames of ``data``).

    Columns: trajectory, camera, frame_index, t, x, y, z (truth, mm), px, py, pz (predicted, mm),
    bend_deg, and condition when the dataset records one.
    """
    run = Path(run)
    if split not in PARTS:
        raise InputError(None, f"unknown split part {split!r}; choose one of {', '.join(PARTS)}")
    model, meta = load_model(run)
    data = Path(data) if data is not None else Path(meta.get("dataset", {}).get("path", ""))
    if not str(data) or not data.exists():
        raise InputError(data, "dataset not found; pass --data DATASET")
    ds = D.open_dataset(data, camera=meta["input"].get("camera", "cam0"))
    if ds.image_size != (meta["input"]["width"], meta["input"]["height"]):
        raise InputError(ds.path / "cache" / "images.npy",
                         f"frames are {ds.image_size[0]}x{ds.image_size[1]}, the model wants "
                         f"{meta['input']['width']}x{meta['input']['height']}")
    if split == "all":
        rows = np.arange(len(ds.frames))
    else:
        trained_on = meta.get("dataset", {}).get("fingerprint")
        if trained_on is not None and trained_on != ds.fingerprint:
            raise InputError(ds.path / "meta" / "info.json", "not the dataset this run was split on "
                             "(fingerprint differs); use --split all to evaluate on all of its frames")
        rows = D.split_rows(ds, D.read_split(run / "split.json"), split)
    if len(rows) == 0:
        raise InputError(run / "split.json", f"the {split} part has no frames in {ds.path}")
    dev = torch.device(device)
    model.to(dev)
    tm = np.asarray(meta["targets"]["mean"], np.float32)
    ts = np.asarray(meta["targets"]["std"], np.float32)
    preds = []
    with torch.no_grad():
        for b in D.batches(rows, batch_size, shuffle=False):
            out = model(model_inputs(ds.read_images(b), meta["normalization"], dev)).cpu().numpy()
            preds.append(out * ts + tm)
    p = np.concatenate(preds)
    f = ds.frames.iloc[rows]
    df = f[["trajectory", "camera", "frame_index", "t", "x", "y", "z"]].reset_index(drop=True)
    df[["px", "py", "pz"]] = p.astype(np.float64)
    df["bend_deg"] = bend_deg(f)
    if "condition" in f:  # prediction_metrics then adds by_condition
        df["condition"] = f["condition"].to_numpy()
    return df


def evaluate_run(run: str | Path, data: str | Path | None = None, *, split: str = "test",
                 report: bool = True) -> dict[str, Any]:
    """The `evaluate --json` object of DESIGN.md (plus per-trajectory figures); writes the report."""
    run = Path(run)
    pred = predict_dataset(run, data, split=split)
    result = prediction_metrics(pred, split=split)
    if report:
        from .models import read_model_meta
        from .report import write_report

        write_report(run, pred, result, read_model_meta(run))
    return result
