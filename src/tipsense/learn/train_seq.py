"""Training of the temporal models (TipNet): windows of consecutive frames from one take, run
causally from a zero state, the loss taken after a short burn-in; validation runs every take from
its first frame to its last with the state carried forward, exactly as the live estimator runs.

The epoch loop is the one both trainers share (loop.run_epochs: early stopping, best weights in
``model.safetensors``, last epoch in ``checkpoint.*`` for ``--resume``); what differs is what a
sample is (a window of paired camera frames + servo angles) and that orientation is learned beside
position. This module is the orchestration; its settings are the run's TipNetRecipe (recipe), its
samples batching's, what it does to them perturb's, its loss losses', the image path's first fit
vision_first's, the runs over whole takes rollout's, and the run folder run_folder's.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from ..data import dataset as D
from ..data import sequences as S
from ..data.validity import COAST_FRAMES
from ..errors import InputError, TipsenseError
from ..fsutil import write_text_atomic
from ..models import build_model
from . import recipe as RC
from .batching import Batcher, statistics
from .loop import cosine_rate, optimizer_step, progress_bar, run_epochs
from .losses import window_loss
from .perturb import drop_runs, servo_gain_offset, window_light_jitter
from .pretrain import image_path_file, load_image_path
from .recipe import TipNetRecipe
from .rollout import validate_takes
from .run_folder import load_checkpoint, read_metrics, record_epoch, save_model_atomic
from .uncertainty import calibrate
from .vision_first import freeze_vision, pretrain_vision, train_mode

# What a TipNetRecipe holds of the architecture beside its arch dict.
_ARCH_FIELDS = ("cameras", "servo", "temporal", "orientation")


def weight_average(net, decay: float):
    """The running average of ``net``'s weights and BatchNorm statistics that training keeps
    (update it with ``update_parameters(net)`` after each step), or None for ``decay`` 0."""
    if decay <= 0:
        return None

    return AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def train_windows_epoch(model, batcher: Batcher, optimizer, recipe: TipNetRecipe, *, epoch: int, jitter,
                        progress=None, task=None, ema=None) -> dict[str, float]:
    """One epoch over the training takes' windows; returns the train loss and MSE (mm²)."""
    train_mode(model)
    rng = np.random.default_rng([recipe.seed, epoch])
    items = S.windows(batcher.takes, batcher.masks, recipe.window, recipe.burn_in, rng=rng)
    chunks = [items[i:i + recipe.batch_size] for i in range(0, len(items), recipe.batch_size)]
    if progress is not None:
        progress.reset(task, total=len(chunks))
    tstd = model.target_std
    sse, count = torch.zeros(3), 0.0
    for chunk in chunks:
        x, servo, valid, learn, xyz, rot_t = batcher.batch(chunk, recipe.window)
        if jitter is not None:
            x = jitter(x)
        learn = learn.clone()
        learn[:, :recipe.burn_in] = False
        if servo is not None:
            servo = servo_gain_offset(servo, rng, gain_sd=recipe.servo_gain_sd, offset_sd_deg=recipe.servo_offset_sd_deg)
        valid = drop_runs(valid, rng, share=recipe.coast_share, start=recipe.burn_in, longest=COAST_FRAMES)
        out = model(x, servo if model.use_servo else None, valid)
        loss, sse_b, n_b = window_loss(out, xyz, rot_t, learn, tstd, model.target_mean, recipe)
        optimizer_step(loss, optimizer, average=ema, model=model)
        sse += sse_b.cpu()
        count += float(n_b)
        if progress is not None:
            progress.advance(task)
    per_axis = (sse / max(count, 1.0)).double().numpy()
    return {"train_loss": float(per_axis.mean()),
            "train_mse": float((per_axis * tstd.detach().cpu().double().numpy() ** 2).mean())}


def fit(dataset, work: Path | None, out: Path, *, recipe: TipNetRecipe | None, settings: dict[str, Any],
        resume: bool, device: torch.device, progress: bool, world: int, model: str = "tipnet") -> dict[str, Any]:
    """Train a sequence model into ``work`` (the run folder being written); returns the summary.
    ``recipe``: a new run's; a resumed run reads its own from the checkpoint, with ``settings``
    (the options given) changing only what --resume may change."""
    if world > 1:
        raise TipsenseError(f"{model} trains in one process (its windows are not sharded over ranks "
                            "yet); run `tipsense train` without torchrun")
    if resume:
        model_state, opt_state, state, saved_parts = load_checkpoint(out)
        recipe = RC.resumed_recipe(RC.saved_recipe(TipNetRecipe, state, out / "checkpoint.json"), settings, out)
    seq = S.open_sequences(dataset, recipe.cameras)
    ds = D.open_dataset(dataset, camera=recipe.cameras[0])  # the same split machinery as every model
    if recipe.servo is None:  # default: use the servo angle when the data has it
        recipe = dataclasses.replace(recipe, servo=seq.has_servo)
    if recipe.servo and not seq.has_servo:
        raise InputError(seq.path / "frames.parquet", "the dataset has no servo_deg column (no servo log); "
                                                      "train the vision-only variant with --no-servo")
    if resume:
        if state["dataset"]["fingerprint"] != seq.fingerprint:
            raise InputError(seq.path / "meta" / "info.json", "fingerprint differs from the dataset this run was trained on")
        split_obj = D.read_split(out / "split.json")
        history = [h for h in read_metrics(out) if h["epoch"] <= state["epoch"]]
    else:
        recipe = recipe.resolved()
        split_obj = D.make_split(ds, recipe.split, seed=recipe.seed)
        history, state = [], {"epoch": 0, "best_val_mse": None, "best_epoch": None, "bad_epochs": 0}
        write_text_atomic(work / "split.json", json.dumps(split_obj, indent=2) + "\n")
    takes = [seq.takes[t] for t in seq.trajectories]
    masks = {p: [S.part_mask(tk, split_obj, p) for tk in takes] for p in ("train", "val", "test")}
    counts = {p: int(sum((m & tk.ok).sum() for m, tk in zip(ms, takes))) for p, ms in masks.items()}
    if counts["train"] == 0 or counts["val"] == 0:
        raise InputError(seq.path, f"the {recipe.split} split left no training or validation frames")

    torch.manual_seed(recipe.seed)
    net = build_model(model, outputs=3, input_size=seq.luma_size, **RC.arch_options(recipe))
    # which weights the image path started from (a resumed run has its own, and its checkpoint says)
    image_path_init = state.get("image_path_init") if resume else None
    weights = image_path_file(recipe.image_path_init)
    if weights is not None and not resume:
        image_path_init = load_image_path(net, weights)
    arch = dict(net.options)  # the full architecture, defaults included
    recipe = dataclasses.replace(recipe, arch={k: v for k, v in arch.items() if k not in _ARCH_FIELDS})
    stats = state.get("statistics") if resume else statistics(seq, takes, masks["train"], net.servo_history)
    net.set_statistics(**stats)
    if resume:
        net.load_state_dict(model_state)
    net.to(device).channels_last()
    optimizer = torch.optim.Adam(net.parameters(), lr=recipe.lr)
    if resume:
        optimizer.load_state_dict(opt_state)
    jitter = window_light_jitter(recipe.jitter, np.random.default_rng([recipe.seed, 7, state["epoch"]]))
    batcher = Batcher(seq, takes, masks["train"], device, net.servo_history)
    pretrain_losses = []
    if not resume and recipe.vision_first_epochs > 0:
        with progress_bar(progress, transient=True) as bar:
            task = bar.add_task("  frames (vision first)", total=None)
            pretrain_losses = pretrain_vision(net, batcher, epochs=recipe.vision_first_epochs,
                                              batch=recipe.vision_first_batch, lr=recipe.vision_first_lr,
                                              seed=recipe.seed, jitter=jitter, progress=bar, task=task)
    if recipe.vision_first_epochs > 0:
        freeze_vision(net)
    ema = weight_average(net, recipe.ema_decay)
    if ema is not None and resume and "ema" in saved_parts:
        ema.load_state_dict(saved_parts["ema"])  # a checkpoint without the average starts one from its weights
    recipe_json = RC.to_json(recipe)
    meta = {
        "architecture": model,
        "arch": arch,
        "input": {"width": seq.luma_size[0], "height": seq.luma_size[1], "camera": recipe.cameras[0],
                  "cameras": list(recipe.cameras), "format": "gray",
                  # the reduction that made the dataset's luma cache: the estimator applies the same
                  "resize": seq.luma_resize,
                  "factor": seq.info.get("luma_size", {}).get("factor")},
        # the training frames' pixel statistics; with arch input_norm "image" (per_image) the network
        # standardises each image on its own instead
        "normalization": {"mean": [stats["image_mean"]], "std": [stats["image_std"]],
                          "per_image": arch.get("input_norm") == "image"},
        # with arch servo_history the mean and spread are per feature of tipsense.data.servo_history
        "servo": {"used": bool(recipe.servo), "history": net.servo_history,
                  "mean_deg": stats["servo_mean"], "std_deg": stats["servo_std"]},
        "targets": {"names": ["x", "y", "z"], "units": "mm", "mean": stats["target_mean"], "std": stats["target_std"],
                    "orientation": "rotation matrix from 6D (Gram-Schmidt)" if recipe.orientation else None},
        "state": {"size": net.hidden, "temporal": recipe.temporal},
        "recipe": recipe_json,
        "command": shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "dataset": {"path": str(Path(dataset).resolve()), "fingerprint": seq.fingerprint},
        "split": {"kind": split_obj["kind"], **counts},
    }
    if image_path_init is not None:
        meta["image_path_init"] = image_path_init  # which weights, exactly (the recipe names the path)
    judged = net if ema is None else ema.module
    checkpoint = {"recipe": recipe_json, "statistics": stats, "normalization": meta["normalization"],
                  "targets": meta["targets"], "dataset": meta["dataset"],
                  **({"image_path_init": image_path_init} if image_path_init is not None else {})}
    t_all = time.perf_counter()
    stopped_early = run_epochs(
        label=model, unit="windows", epochs=recipe.epochs, state=state, history=history, patience=recipe.patience,
        optimizer=optimizer, show=progress, rate=lambda epoch: cosine_rate(recipe.lr, epoch, recipe.epochs),
        train_epoch=lambda epoch, bar, task: train_windows_epoch(net, batcher, optimizer, recipe, epoch=epoch,
                                                                 jitter=jitter, progress=bar, task=task, ema=ema),
        validate=lambda: validate_takes(judged, seq, takes, masks["val"], device),
        record=lambda rows: record_epoch(work, net, optimizer, state=state, history=rows, meta=meta,
                                         patience=recipe.patience, world=1, device=device, judged=judged,
                                         extra=None if ema is None else {"ema": ema}, stop_on=recipe.stop_on,
                                         checkpoint=checkpoint))
    calibration = finish(work, net, seq, takes, masks, device, seed=recipe.seed)
    return {"run": str(out), "epochs_run": state["epoch"], "best_epoch": state["best_epoch"],
            "best_val_mse": state["best_val_mse"], "stopped_early": stopped_early,
            "seconds": time.perf_counter() - t_all, "train_frames": counts["train"], "history": history,
            "calibration": calibration, "vision_pretrain_losses": pretrain_losses}


def finish(work: Path | None, net, seq: S.SequenceData, takes: list[S.Take], masks: dict, device, *, seed: int):
    """The best epoch's weights, calibrated on the validation split (sigma temperatures, validity
    thresholds, novelty; see tipsense.learn.uncertainty), written back as the run's model."""
    if work is None:
        return None
    net.load_state_dict({k: v.to(device) for k, v in load_file(str(work / "model.safetensors")).items()})
    validity, report = calibrate(net, seq, takes, masks, device, seed=seed)
    meta = json.loads((work / "model.json").read_text())
    meta.pop("schema", None)
    meta["validity"] = validity.to_json()
    meta["uncertainty"] = {"sigma": "one standard deviation per axis (mm) and of the orientation (deg), "
                                    "calibrated on the validation split", **report}
    save_model_atomic(work, net, meta)
    return report
