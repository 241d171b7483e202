"""Training on a small synthetic dataset: outputs, resume, determinism, no pickle."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pandas as pd
import pytest
import torch
from safetensors.torch import load_file
from synthetic_dataset import write_synthetic_dataset

from tipsense.errors import OutputExistsError
from tipsense.learn.evaluate import predict_dataset
from tipsense.learn.train import train
from tipsense.models import load_model

KW = dict(model="simplecnn", epochs=4, batch_size=16, progress=False, device="cpu", patience=10)


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("d") / "ds", trajectories=5, frames=30)


@pytest.fixture(scope="module")
def run4(ds_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("r") / "run4"
    train(ds_path, out, **KW)
    return out


def test_run_folder_contents(run4, ds_path):
    names = {p.name for p in run4.iterdir()}
    assert {"model.safetensors", "model.json", "split.json", "metrics.csv", "checkpoint.safetensors",
            "checkpoint.json"} <= names
    assert not [n for n in names if n.startswith(".")]  # no temporary leftovers
    meta = json.loads((run4 / "model.json").read_text())
    info = json.loads((ds_path / "meta" / "info.json").read_text())
    assert meta["input"]["camera"] == "cam0" and meta["input"]["width"] == 32
    assert meta["dataset"]["fingerprint"] == info["fingerprint"]
    assert meta["recipe"]["jitter"] == 0.2 and meta["recipe"]["split"] == "trajectory"
    assert "config" not in meta  # the recipe is written once
    assert len(meta["normalization"]["mean"]) == 3 and meta["command"]
    m = pd.read_csv(run4 / "metrics.csv")
    assert list(m["epoch"]) == [1, 2, 3, 4]
    assert m["train_mse"].iloc[-1] < m["train_mse"].iloc[0]  # it learns
    assert meta["training"]["best_epoch"] == int(m["val_mse"].idxmin()) + 1


def test_existing_out_is_refused(run4, ds_path):
    with pytest.raises(OutputExistsError):
        train(ds_path, run4, **KW)


def test_model_folder_loads_without_pickle(run4, monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    model, meta = load_model(run4)
    assert meta["architecture"] == "simplecnn"
    assert set(load_file(str(run4 / "model.safetensors"))) == set(model.state_dict())
    pred = predict_dataset(run4)
    assert np.isfinite(pred[["px", "py", "pz"]].to_numpy()).all()


def test_resume_continues_where_it_stopped(ds_path, run4, tmp_path):
    out = tmp_path / "run"
    train(ds_path, out, **{**KW, "epochs": 2})
    train(ds_path, out, **{**KW, "epochs": 4}, resume=True)
    a, b = pd.read_csv(out / "metrics.csv"), pd.read_csv(run4 / "metrics.csv")
    assert list(a["epoch"]) == [1, 2, 3, 4]
    cols = ["train_loss", "val_loss", "val_rmse_x"]
    np.testing.assert_allclose(a[cols].to_numpy(), b[cols].to_numpy(), rtol=1e-4)
    wa, wb = load_file(str(out / "checkpoint.safetensors")), load_file(str(run4 / "checkpoint.safetensors"))
    for k in wb:
        torch.testing.assert_close(wa[k].float(), wb[k].float(), rtol=1e-4, atol=1e-5)


def test_early_stopping_keeps_the_best(ds_path, tmp_path):
    out = tmp_path / "run"
    s = train(ds_path, out, **{**KW, "epochs": 12, "patience": 1, "lr": 0.05})
    m = pd.read_csv(out / "metrics.csv")
    assert s["stopped_early"] and len(m) < 12
    assert s["best_epoch"] == int(m["val_mse"].idxmin()) + 1 == len(m) - 1


def test_same_seed_same_model(ds_path, tmp_path):
    kw = {**KW, "epochs": 1}
    train(ds_path, tmp_path / "a", **kw)
    train(ds_path, tmp_path / "b", **kw)
    wa, wb = load_file(str(tmp_path / "a" / "model.safetensors")), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_no_normalize_and_frame_split_recorded(ds_path, tmp_path):
    train(ds_path, tmp_path / "r", **{**KW, "epochs": 1}, normalize=False, split="frame", jitter=0)
    meta = json.loads((tmp_path / "r" / "model.json").read_text())
    assert meta["normalization"] == {"mean": None, "std": None}
    split = json.loads((tmp_path / "r" / "split.json").read_text())
    assert split["kind"] == "frame" and isinstance(split["test"][0], int)
