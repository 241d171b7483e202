"""Training: ``train`` is the entry of both families; the seed's networks train here, an explicit
loop you can read top to bottom (``train_frames_epoch``, ``validate_frames``, loop.run_epochs), and
TipNet in train_seq. Every setting of a run is its recipe (tipsense.learn.recipe).

The seed's recipe: MSE on standardised targets, Adam, early stopping on the validation MSE (mm²) with a patience, the best
weights kept in ``model.safetensors``, the last epoch's weights and optimiser state in
``checkpoint.safetensors`` + ``checkpoint.json`` for ``--resume`` (no pickle anywhere).

Under ``torchrun --nproc_per_node N`` it trains with DistributedDataParallel (gloo on CPU, NCCL on
CUDA). Every rank builds the same global batch (seeded by epoch) and takes a contiguous share;
losses are scaled so the averaged gradient equals the one-process gradient of the global batch;
BatchNorm statistics are reduced over the global batch; ColorJitter parameters are drawn for the
global batch from a (seed, epoch, step) generator. So N processes train the model one process
would, up to float rounding. Only rank 0 writes.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import kornia.augmentation as K
import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.nn.functional import all_reduce

from ..data import dataset as D
from ..data.augment import adjust_hue_turns
from ..data.preprocess import model_inputs, normalize, to_unit_float
from ..errors import InputError, OutputExistsError, TipsenseError
from ..fsutil import KeepOnCtrlC, atomic_dir, write_text_atomic
from ..models import DEFAULT_MODEL, MODELS, build_model, is_sequence
from ..prepare.reduce import RESIZE_NAME
from . import recipe as RC
from . import train_seq
from .loop import optimizer_step, run_epochs
from .recipe import Recipe, SeedRecipe
from .run_folder import load_checkpoint, read_metrics, record_epoch

# Jitter parameters that have one value per image (the rest of kornia's dict is batch-wide).
_PER_IMAGE = ("brightness_factor", "contrast_factor", "saturation_factor", "hue_factor", "batch_prob")


# ------------------------------------------------------------------------------ distributed


def _dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


class _GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm over the global batch of all ranks (torch's SyncBatchNorm refuses CPU tensors).

    The sums go through the autograd-aware all_reduce, so the backward pass is the one of a
    single BatchNorm over the whole batch. Same state_dict keys as nn.BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)

        c = x.shape[1]
        count = torch.full((1,), x.numel() / c, dtype=x.dtype, device=x.device)
        stats = all_reduce(torch.cat([x.sum((0, 2, 3)), (x * x).sum((0, 2, 3)), count]))
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c:2 * c] / n - mean * mean).clamp_min(0)
        with torch.no_grad():
            m = self.momentum
            self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
            self.running_var.mul_(1 - m).add_(var.detach() * n / (n - 1), alpha=m)
            self.num_batches_tracked += 1
        shape = (1, c, 1, 1)
        y = (x - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        return y * self.weight.view(shape) + self.bias.view(shape)


def _global_batchnorm(module: nn.Module) -> nn.Module:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d) and not isinstance(child, _GlobalBatchNorm2d):
            new = _GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine)
            new.load_state_dict(child.state_dict())
            setattr(module, name, new)
        else:
            _global_batchnorm(child)
    return module


def _all_sum(values: list[float], device: torch.device, world: int) -> np.ndarray:
    t = torch.tensor(values, dtype=torch.float64, device=device)
    if world > 1:
        dist.all_reduce(t)
    return t.cpu().numpy()


# ------------------------------------------------------------------------------ inputs


def color_jitter(strength: float):
    """kornia ColorJitter with one value for brightness, contrast, saturation and hue (0: none),
    its hue step replaced by tipsense.data.augment's closed form (the same images, 1.9x faster)."""
    if strength <= 0:
        return None

    class ColorJitter(K.ColorJitter):
        # kornia (0.9) applies its steps in a drawn order through this method, hue in turns; a
        # kornia without it keeps its own hue step, which gives the same images, only slower
        def _adjust_hue_turns(self, image, factor):
            return adjust_hue_turns(image, factor)

    return ColorJitter(strength, strength, strength, min(strength, 0.5), p=1.0)


def _jitter(aug, x: torch.Tensor, *, key: list[int], global_n: int, lo: int) -> torch.Tensor:
    """Apply this rank's rows [lo, lo+len(x)) of jitter parameters drawn for the whole global batch."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(np.random.default_rng(key).integers(2**62)))
        params = aug.forward_parameters(torch.Size((global_n, *x.shape[1:])))
    params = {k: (v[lo:lo + len(x)] if k in _PER_IMAGE else v) for k, v in params.items()}
    params["forward_input_shape"] = torch.tensor(x.shape)
    params = {k: v.to(x.device) if torch.is_tensor(v) and k != "forward_input_shape" else v for k, v in params.items()}
    return aug(x, params=params)


# ------------------------------------------------------------------------------ the loop


def train_frames_epoch(model, ds, batch_list, optimizer, *, norm, tmean, tstd, aug, device, epoch, seed,
                       rank=0, world=1, progress=None, task=None) -> dict[str, float]:
    """One pass over the training batches; returns the global train loss and MSE (mm²)."""
    model.train()
    sse = np.zeros(3)
    n_total = 0
    for step, batch in enumerate(batch_list):
        part = D.shard(batch, rank, world)
        lo = sum(len(p) for p in np.array_split(batch, world)[:rank])
        x = to_unit_float(torch.from_numpy(ds.read_images(part)).to(device))
        if aug is not None:  # on [0, 1] images, before normalisation, like the seed
            x = _jitter(aug, x, key=[seed, epoch, step], global_n=len(batch), lo=lo)
        x = normalize(x, norm["mean"], norm["std"]) if norm else x
        y = (torch.from_numpy(ds.targets(part)).to(device) - tmean) / tstd
        out = model(x)
        err2 = (out - y).pow(2)
        # scaled so that DDP's gradient average equals the gradient of the global-batch mean
        loss = err2.sum() / (len(batch) * 3) * world
        optimizer_step(loss, optimizer)
        sse += err2.detach().sum(0).cpu().double().numpy()
        n_total += len(part)
        if progress is not None:
            progress.advance(task)
    s = _all_sum([*sse, n_total], device, world)
    per_axis = s[:3] / s[3]
    return {"train_loss": float(per_axis.mean()), "train_mse": float((per_axis * tstd.cpu().double().numpy() ** 2).mean())}


@torch.no_grad()
def validate_frames(model, ds, rows, *, norm, tmean, tstd, device, batch_size=64, rank=0, world=1) -> dict[str, float]:
    """Loss (standardised targets) and per-axis RMSE (mm) of ``rows``, sharded over the ranks."""
    model.eval()
    mine = D.shard(np.asarray(rows), rank, world)
    sse = np.zeros(3)
    for b in D.batches(mine, batch_size, shuffle=False):
        out = model(model_inputs(ds.read_images(b), norm, device))
        y = (torch.from_numpy(ds.targets(b)).to(device) - tmean) / tstd
        sse += (out - y).pow(2).sum(0).cpu().double().numpy()
    s = _all_sum([*sse, len(mine)], device, world)
    per_axis = s[:3] / max(s[3], 1)
    mm2 = per_axis * tstd.cpu().double().numpy() ** 2
    return {"val_loss": float(per_axis.mean()), "val_mse": float(mm2.mean()),
            **{f"val_rmse_{a}": float(np.sqrt(v)) for a, v in zip("xyz", mm2)}}


# ------------------------------------------------------------------------------ entry point


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise TipsenseError(f"unknown device {device!r}; use auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TipsenseError(f"device {device!r} asked for, but torch sees no CUDA GPU")
    return dev


def train(
    dataset: str | Path,
    out: str | Path,
    *,
    model: str = DEFAULT_MODEL,
    recipe: Recipe | None = None,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    **settings: Any,
) -> dict[str, Any]:
    """Train a model on a dataset folder into the run folder ``out``; returns a summary.

    ``recipe``: a TipNetRecipe (tipnet) or SeedRecipe (the seed's networks), default a new run's;
    ``settings`` are fields of it to replace (None: not given), e.g. ``epochs=3``, ``split="frame"``,
    ``arch={...}`` (TipNet options over the recipe's). Settings of the other family are ignored, as
    the CLI's are.

    With ``resume=True`` the run's own recipe (from its checkpoint) is used and training continues
    from its last checkpoint up to ``epochs`` with the given ``patience``; another setting given
    that contradicts the saved recipe is an error.
    """
    out = Path(out)
    if model.lower() not in MODELS:
        raise TipsenseError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")
    family = RC.recipe_class(is_sequence(model))
    unknown = sorted(k for k in settings if k not in RC.ALL_SETTINGS)
    if unknown:
        raise TipsenseError(f"unknown training setting {unknown[0]!r}")
    if not resume:
        recipe = RC.new_recipe(family, recipe, settings)
    if is_sequence(model) and not resume:
        try:  # a bad architecture option is said in one line, before anything is read or written
            build_model(model, cameras=len(recipe.cameras), servo=bool(recipe.servo), temporal=recipe.temporal,
                        orientation=bool(recipe.orientation), **recipe.arch)
        except (ValueError, TypeError) as e:
            raise TipsenseError(f"{model}: {e}") from None
    if resume and not out.is_dir():
        raise InputError(out, "--resume: no such run folder")
    if not resume and out.exists():
        raise OutputExistsError(out)

    rank, world, local_rank = _dist_env()
    dev = resolve_device(device)
    if dev.type == "cuda" and world > 1:
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    started_here = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        started_here = True
        if dev.type == "cpu":  # the cores are shared by the ranks
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    try:
        ctx = atomic_dir(out) if rank == 0 and not resume else contextlib.nullcontext(out if rank == 0 else None)
        keep = KeepOnCtrlC("checkpoint.json")  # Ctrl-C after an epoch: keep the run for --resume
        with ctx as work, keep.guard(work):
            if is_sequence(model):
                summary = train_seq.fit(dataset, work, out, recipe=recipe, settings=settings, resume=resume,
                                        device=dev, progress=progress, world=world, model=model.lower())
            else:
                summary = _fit(dataset, work, out, model=model.lower(), recipe=recipe, settings=settings,
                               resume=resume, device=dev, progress=progress, rank=rank, world=world)
            if world > 1:
                dist.barrier()
    finally:
        if started_here:
            dist.destroy_process_group()
    keep.raise_if_stopped(out, f"continue with: tipsense train {dataset} --out {out} --model {model} --resume")
    return summary


def _fit(dataset, work: Path | None, out: Path, *, model: str, recipe: SeedRecipe | None, settings, resume,
         device, progress, rank, world) -> dict[str, Any]:
    main = rank == 0
    if resume:
        model_state, opt_state, state, _ = load_checkpoint(out)
        recipe = RC.resumed_recipe(RC.saved_recipe(SeedRecipe, state, out / "checkpoint.json"), settings, out)
        ds = D.open_dataset(dataset, camera=recipe.camera)
        if state["dataset"]["fingerprint"] != ds.fingerprint:
            raise InputError(ds.path / "meta" / "info.json", "fingerprint differs from the dataset this run was trained on")
        split_obj = D.read_split(out / "split.json")
        norm, targets = state["normalization"], state["targets"]
        # metrics.csv is written before the checkpoint: rows past the checkpoint's epoch belong to
        # an epoch that is about to be trained again.
        history = [h for h in read_metrics(out) if h["epoch"] <= state["epoch"]]
    else:
        ds = D.open_dataset(dataset, camera=recipe.camera)
        split_obj = D.make_split(ds, recipe.split, seed=recipe.seed)
        train_rows = D.split_rows(ds, split_obj, "train")
        if recipe.normalize:
            m, s = D.channel_stats(ds, train_rows)
            norm = {"mean": m, "std": s}
        else:
            norm = {"mean": None, "std": None}
        tm, ts = D.target_stats(ds, train_rows)
        targets = {"names": list(D.TARGETS), "units": "mm", "mean": tm, "std": ts}
        history, state = [], {"epoch": 0, "best_val_mse": None, "best_epoch": None, "bad_epochs": 0}
        if main:
            write_text_atomic(work / "split.json", json.dumps(split_obj, indent=2) + "\n")
    rows = {p: D.split_rows(ds, split_obj, p) for p in ("train", "val", "test")}
    if len(rows["train"]) == 0 or len(rows["val"]) == 0:
        raise InputError(ds.path, f"the {recipe.split} split left no training or validation frames")

    torch.manual_seed(recipe.seed)
    net = build_model(model, outputs=3, input_size=ds.image_size)
    if resume:
        net.load_state_dict(model_state)
    if world > 1:
        net = _global_batchnorm(net)
    net.to(device)
    model_for_step = net
    if world > 1:
        model_for_step = nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.Adam(net.parameters(), lr=recipe.lr)
    if resume:
        optimizer.load_state_dict(opt_state)
    aug = color_jitter(recipe.jitter)
    tmean = torch.tensor(targets["mean"], dtype=torch.float32, device=device)
    tstd = torch.tensor(targets["std"], dtype=torch.float32, device=device)
    normd = norm if norm["mean"] is not None else None

    recipe_json = RC.to_json(recipe)
    meta = {
        "architecture": model,
        "input": {"width": ds.image_size[0], "height": ds.image_size[1], "camera": ds.camera, "resize": RESIZE_NAME},
        "normalization": norm,
        "targets": targets,
        "recipe": recipe_json,
        "command": shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "dataset": {"path": str(Path(dataset).resolve()), "fingerprint": ds.fingerprint},
        "split": {"kind": split_obj["kind"], **{p: int(len(r)) for p, r in rows.items()}},
    }
    checkpoint = {"recipe": recipe_json, "normalization": norm, "targets": targets, "dataset": meta["dataset"]}

    def train_epoch(epoch, bar, task):
        blist = D.batches(rows["train"], recipe.batch_size, shuffle=True, seed=recipe.seed, epoch=epoch)
        bar.reset(task, total=len(blist))
        return train_frames_epoch(model_for_step, ds, blist, optimizer, norm=normd, tmean=tmean, tstd=tstd, aug=aug,
                                  device=device, epoch=epoch, seed=recipe.seed, rank=rank, world=world,
                                  progress=bar, task=task)

    t_all = time.perf_counter()
    stopped_early = run_epochs(
        label=model, unit="batches", epochs=recipe.epochs, state=state, history=history, patience=recipe.patience,
        optimizer=optimizer, show=progress and main, train_epoch=train_epoch,
        validate=lambda: validate_frames(net, ds, rows["val"], norm=normd, tmean=tmean, tstd=tstd, device=device,
                                         batch_size=max(64, recipe.batch_size), rank=rank, world=world),
        record=lambda history: record_epoch(work if main else None, net, optimizer, state=state, history=history,
                                            meta=meta, patience=recipe.patience, world=world, device=device,
                                            checkpoint=checkpoint))
    return {"run": str(out), "epochs_run": state["epoch"], "best_epoch": state["best_epoch"],
            "best_val_mse": state["best_val_mse"], "stopped_early": stopped_early,
            "seconds": time.perf_counter() - t_all, "train_frames": int(len(rows["train"])),
            "history": history}
