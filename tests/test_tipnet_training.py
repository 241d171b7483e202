"""TipNet's training loop: the weights it keeps are an average over the optimizer's steps, a
resumed run carries that average and its own recipe on, a new run reads the servo history, stops on
position and orientation together and fits the image path first, as many epochs as it has."""

from __future__ import annotations

import csv
import dataclasses
import json

import pytest
import torch
from deploy_helpers import prepared_dataset
from safetensors.torch import load_file

from tipsense.errors import InputError
from tipsense.learn.recipe import VISION_FIRST_EPOCHS, TipNetRecipe
from tipsense.learn.train import train
from tipsense.models import build_model

KW = dict(model="tipnet", split="frame", seed=0, device="cpu", progress=False)


def _epochs(run):
    with (run / "metrics.csv").open() as f:
        return [int(row["epoch"]) for row in csv.DictReader(f)]


def test_the_saved_model_is_the_weight_average_and_resume_carries_it_on(tiny_study, tmp_path_factory, tmp_path):
    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    run = tmp_path / "run"
    train(dataset, run, epochs=1, patience=50, **KW)
    ckpt = load_file(str(run / "checkpoint.safetensors"))
    raw = {k[len("model/"):]: v for k, v in ckpt.items() if k.startswith("model/")}
    average = {k[len("ema/module."):]: v for k, v in ckpt.items() if k.startswith("ema/module.")}
    assert average.keys() == raw.keys() and "ema/n_averaged" in ckpt
    assert int(ckpt["ema/n_averaged"]) > 1  # one update per optimizer step
    name = "head.2.weight"
    assert not torch.equal(raw[name], average[name])  # the average lags the weights being trained
    # one epoch: it is the best, and the model a user loads is its average (calibration moves buffers only)
    assert torch.equal(load_file(str(run / "model.safetensors"))[name], average[name])

    summary = train(dataset, run, epochs=3, resume=True, **KW)
    assert summary["epochs_run"] == 3 and _epochs(run) == [1, 2, 3]
    resumed = load_file(str(run / "checkpoint.safetensors"))
    # counted on from the first run's steps, not restarted at the resumed weights
    assert int(resumed["ema/n_averaged"]) > int(ckpt["ema/n_averaged"])


def test_a_new_run_records_its_whole_recipe_reads_the_servo_history_and_keeps_the_best_score(
        tiny_study, tmp_path_factory, tmp_path):
    """The defaults of a new run: today's architecture (the pooled trunk with its camera-only estimate
    and gate), vision first for as many epochs as the run has, the servo angle's recent past as
    input (statistics per feature, recorded for export and the estimator), and early stopping on
    the validation score of position and orientation together; model.json holds every setting."""
    from tipsense.data.servo_history import SERVO_HISTORY_SIZE

    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    run = tmp_path / "run"
    summary = train(dataset, run, epochs=3, patience=50, **KW)
    meta = json.loads((run / "model.json").read_text())
    recipe = meta["recipe"]
    assert set(recipe) == {f.name for f in dataclasses.fields(TipNetRecipe)} and len(recipe) >= 10
    assert recipe["epochs"] == 3 and recipe["split"] == "frame" and recipe["stop_on"] == "score"
    assert recipe["servo"] is True and recipe["cameras"] == ["cam0", "cam1"]
    # vision first follows the run's epochs (at most VISION_FIRST_EPOCHS) and the image path stays fixed
    assert recipe["vision_first_epochs"] == len(summary["vision_pretrain_losses"]) == 3 < VISION_FIRST_EPOCHS
    default = build_model("tipnet").options
    shape = ("stem", "widths", "strides", "spatial", "max_pools", "fusion")
    assert {k: meta["arch"][k] for k in shape} == {k: default[k] for k in shape} == \
        {"stem": "conv", "widths": [16, 32, 64], "strides": [2, 1, 1], "spatial": "flat", "max_pools": [2, 2, 2],
         "fusion": "gated"}
    assert meta["arch"]["servo_history"] is True and recipe["arch"]["servo_history"] is True
    assert meta["servo"]["history"] is True and len(meta["servo"]["std_deg"]) == SERVO_HISTORY_SIZE
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    scores = [float(r["val_score"]) for r in rows]
    assert all(float(r["val_orientation_deg"]) > 0 for r in rows) and all(s > 0 for s in scores)
    assert meta["training"]["best_epoch"] == 1 + scores.index(min(scores))
    # the servo angle alone, on request: the input a model folder written before the history reads
    old = tmp_path / "angle"
    train(dataset, old, epochs=1, arch={"servo_history": False}, **KW)
    assert json.loads((old / "model.json").read_text())["arch"]["servo_history"] is False


def test_a_variant_is_a_replaced_recipe_and_its_model_json_says_so(tiny_study, tmp_path_factory, tmp_path):
    """dataclasses.replace of the recipe is how a variant trains (benchmarks/tipnet_training_variants.py):
    its settings reach the run and are written into its model.json, unlike a default run's; vision
    first's length, named, is kept whatever the epochs."""
    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    variant = dataclasses.replace(TipNetRecipe(), split="frame", epochs=1, ema_decay=0.0, jitter=0.0,
                                  vision_first_epochs=4, window=16, burn_in=4)
    run = tmp_path / "run"
    summary = train(dataset, run, model="tipnet", recipe=variant, device="cpu", progress=False)
    losses = summary["vision_pretrain_losses"]
    assert len(losses) == 4 and losses[-1] < 0.7 * losses[0]  # the image path learns frame by frame
    recipe = json.loads((run / "model.json").read_text())["recipe"]
    assert (recipe["ema_decay"], recipe["jitter"], recipe["window"], recipe["burn_in"], recipe["vision_first_epochs"]) \
        == (0.0, 0.0, 16, 4, 4)
    assert not any(k.startswith("ema/") for k in load_file(str(run / "checkpoint.safetensors")))  # no average kept
    resumed = train(dataset, run, model="tipnet", epochs=2, resume=True, device="cpu", progress=False)
    assert resumed["vision_pretrain_losses"] == []  # not fitted again over trained weights
    assert json.loads((run / "model.json").read_text())["recipe"] == {**recipe, "epochs": 2}


def test_resume_keeps_the_saved_recipe_and_refuses_an_option_that_contradicts_it(tiny_study, tmp_path_factory,
                                                                                 tmp_path):
    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    run = tmp_path / "run"
    train(dataset, run, epochs=1, jitter=0.0, lr=1e-3, **KW)
    for option in ({"jitter": 0.2}, {"lr": 3e-3}, {"arch": {"input_norm": "image"}}, {"split": "trajectory"}):
        with pytest.raises(InputError, match="--resume: the run was trained with") as e:
            train(dataset, run, epochs=2, resume=True, **{**KW, **option})
        assert str(run) in str(e.value)
    assert _epochs(run) == [1]  # nothing trained by the refused calls
    # the same values again, and new epochs and patience, continue it with its own recipe
    train(dataset, run, epochs=2, patience=3, resume=True, jitter=0.0, **KW)
    recipe = json.loads((run / "model.json").read_text())["recipe"]
    assert _epochs(run) == [1, 2] and (recipe["jitter"], recipe["lr"], recipe["patience"]) == (0.0, 1e-3, 3)


def test_after_vision_first_the_image_path_stays_fixed(tiny_study, tmp_path_factory, tmp_path):
    """The windows leave the trunk, its BatchNorm statistics and the camera-only estimate's head as
    vision first fitted them, a resumed run too, while the fusion and the gate train on."""
    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    run = tmp_path / "run"
    train(dataset, run, epochs=1, patience=50, **KW)
    first = load_file(str(run / "checkpoint.safetensors"))
    train(dataset, run, epochs=2, patience=50, resume=True, **KW)
    second = load_file(str(run / "checkpoint.safetensors"))
    vision = [k for k in first if k.startswith(("model/trunk.", "model/keypoints.", "model/camera_only_head."))]
    assert any("running_mean" in k for k in vision) and any("camera_only_head" in k for k in vision)
    assert all(torch.equal(first[k], second[k]) for k in vision)
    assert not torch.equal(first["model/head.0.weight"], second["model/head.0.weight"])
    assert not torch.equal(first["model/gate.0.weight"], second["model/gate.0.weight"])


def test_without_vision_first_the_windows_train_the_image_path(tiny_study, tmp_path_factory, tmp_path):
    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    run = tmp_path / "run"
    summary = train(dataset, run, epochs=1, vision_first_epochs=0, **KW)
    meta = json.loads((run / "model.json").read_text())
    assert summary["vision_pretrain_losses"] == [] and meta["recipe"]["vision_first_epochs"] == 0
    torch.manual_seed(0)  # the run's initialisation (seed 0)
    start = build_model("tipnet", input_size=(meta["input"]["width"], meta["input"]["height"]))
    trained = load_file(str(run / "checkpoint.safetensors"))["model/trunk.0.0.weight"]
    assert trained.shape == start.trunk[0][0].weight.shape
    assert not torch.equal(trained, start.trunk[0][0].weight)  # the windows moved the image path
