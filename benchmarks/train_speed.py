"""Training speed of the default TipNet against SimpleCNN, in the same run, each with its own
recipe (TipNet: windows of paired grey frames + servo, per-window jitter; SimpleCNN: the seed's
224x224 colour frames with ColorJitter 0.2), and the data loader's own rate measured alone.

    python benchmarks/train_speed.py [--data DATASET] [--batches 8] [--threads N]

A sample is one labelled time step: one frame for SimpleCNN, one frame of each camera (plus the
servo angle) for TipNet. Without --data it writes a synthetic dataset (tests/synthetic_dataset.py,
224x224 colour cache and a 120x90 luma cache, as prepare writes for 480x360 cameras) to a temporary
folder. Prints human-readable lines, then one JSON line whose ``tipnet_over_simplecnn`` is the
ratio of training samples/s (the issue's target: at least 5x).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from tipsense.data import dataset as D  # noqa: E402
from tipsense.data.preprocess import normalize, to_unit_float  # noqa: E402
from tipsense.learn import batching as B  # noqa: E402
from tipsense.learn import losses as LS  # noqa: E402
from tipsense.learn import perturb as P  # noqa: E402
from tipsense.learn import train_seq as TS  # noqa: E402
from tipsense.learn import vision_first as VF  # noqa: E402
from tipsense.learn.loop import optimizer_step  # noqa: E402
from tipsense.learn.recipe import TipNetRecipe  # noqa: E402
from tipsense.learn.train import _jitter, color_jitter  # noqa: E402
from tipsense.models import build_model  # noqa: E402


def rate(fn, n_batches: int, batch_size: int) -> float:
    fn(0)  # warm-up
    t = time.perf_counter()
    for i in range(n_batches):
        fn(i + 1)
    return n_batches * batch_size / (time.perf_counter() - t)


def tipnet_step(data: Path, recipe: TipNetRecipe):
    """One TipNet training step on a batch of windows, as train_seq trains it with ``recipe``;
    returns (step, scored samples per step, vision first's step)."""
    from tipsense.data import sequences as S

    seq = S.open_sequences(data)
    takes = [seq.takes[t] for t in seq.trajectories]
    masks = [np.ones(len(tk.t), bool) for tk in takes]
    torch.manual_seed(0)
    net = build_model("tipnet", input_size=seq.luma_size, servo=seq.has_servo, **recipe.arch).channels_last()  # as train builds it
    net.set_statistics(**B.statistics(seq, takes, masks, net.servo_history))
    # the windows train a copy, its image path frozen as after vision first
    win = copy.deepcopy(net)
    VF.freeze_vision(win)
    opt = torch.optim.Adam([p for p in win.parameters() if p.requires_grad], 2e-3)
    batcher = B.Batcher(seq, takes, masks, torch.device("cpu"), net.servo_history)
    rng = np.random.default_rng(0)
    jitter = P.window_light_jitter(recipe.jitter, rng)
    per_step = recipe.batch_size
    VF.train_mode(win)
    net.train()
    ema = TS.weight_average(win, recipe.ema_decay)

    def pick(length: int) -> tuple[int, int]:  # a random window of ``length`` frames inside one take
        k = int(rng.integers(len(takes)))
        return k, int(rng.integers(0, max(1, len(takes[k].t) - length + 1)))

    def step(i):
        items = [pick(recipe.window) for _ in range(per_step)]
        x, servo, valid, learn, xyz, rot = batcher.batch(items, recipe.window)
        learn[:, :recipe.burn_in] = False
        out = win(jitter(x), servo, valid)
        loss, _, _ = LS.window_loss(out, xyz, rot, learn, win.target_std, win.target_mean, recipe)
        # training keeps the average of the weights after every step
        optimizer_step(loss, opt, average=ema, model=win)

    head = VF.camera_only_head_for(net)
    vision_opt = torch.optim.Adam(VF.vision_parameters(net, head), recipe.vision_first_lr)

    def vision_step(i):  # vision first: single frames through the image path and its head
        items = [pick(1) for _ in range(recipe.vision_first_batch)]
        VF.vision_step(net, head, vision_opt, batcher, items, jitter)

    # a window's burn-in frames are computed but not scored: count only the scored samples
    return step, per_step * (recipe.window - recipe.burn_in), vision_step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="dataset folder (default: a synthetic 224x224 one)")
    ap.add_argument("--batches", type=int, default=8, help="timed batches per measurement")
    ap.add_argument("--batch-size", type=int, default=32, help="batch size")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    tmp = None
    if a.data is None:
        from synthetic_dataset import write_synthetic_dataset

        tmp = tempfile.TemporaryDirectory()
        a.data = write_synthetic_dataset(Path(tmp.name) / "ds", trajectories=4, frames=160, size=(224, 224),
                                         luma_size=(120, 90))
    ds = D.open_dataset(a.data)
    rows = np.arange(len(ds.frames))
    bl = D.batches(rows, a.batch_size, shuffle=True, seed=0, epoch=0)
    mean, std = D.channel_stats(ds, rows)
    B = a.batch_size
    pick = lambda i: bl[i % len(bl)]  # noqa: E731

    def load(i):
        b = pick(i)
        x = normalize(to_unit_float(ds.read_images(b)), mean, std)
        y = torch.from_numpy(ds.targets(b))
        return x, y

    aug = color_jitter(0.2)
    x0 = to_unit_float(ds.read_images(bl[0]))

    def jit(i):
        _jitter(aug, x0, key=[0, 0, i], global_n=len(x0), lo=0)

    torch.manual_seed(0)
    net = build_model("simplecnn", input_size=ds.image_size)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    net.train()

    def step(i, with_jitter=False):
        b = pick(i)
        x = to_unit_float(ds.read_images(b))
        if with_jitter:
            x = _jitter(aug, x, key=[0, 0, i], global_n=len(x), lo=0)
        x = normalize(x, mean, std)
        loss = (net(x) - torch.from_numpy(ds.targets(b))).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    recipe = TipNetRecipe()
    tip_step, tip_samples, tip_vision_step = tipnet_step(a.data, recipe)
    # interleaved, so a change in the shared machine's load hits both models alike
    r_load = rate(load, a.batches * 4, B)
    r_jit = rate(jit, a.batches, B)
    r_step = rate(step, a.batches, B)
    r_step_j, r_tip, r_vis = [], [], []
    for _ in range(2):
        r_step_j.append(rate(lambda i: step(i, True), a.batches // 2 or 1, B))
        r_tip.append(rate(tip_step, a.batches // 2 or 1, tip_samples))
        r_vis.append(rate(tip_vision_step, a.batches // 2 or 1, recipe.vision_first_batch))
    r_step_j, r_tip, r_vis = float(np.median(r_step_j)), float(np.median(r_tip)), float(np.median(r_vis))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, images {ds.image_size[0]}x{ds.image_size[1]}, batch {B}")
    print(f"loader alone (memmap gather + to_unit_float + normalize): {r_load:9.0f} samples/s")
    print(f"ColorJitter 0.2 alone (kornia, CPU):                      {r_jit:9.0f} samples/s")
    print(f"SimpleCNN train step, no jitter:                           {r_step:9.1f} samples/s")
    print(f"SimpleCNN train step, with jitter (the recipe):            {r_step_j:9.1f} samples/s")
    print(f"TipNet train step (2 cameras + servo, jitter, windows):   {r_tip:9.1f} samples/s")
    print(f"TipNet vision first (2 cameras, single frames, jitter):   {r_vis:9.1f} samples/s")
    print(f"loader / train step: {r_load / r_step_j:.0f}x;  TipNet / SimpleCNN: {r_tip / r_step_j:.1f}x "
          f"(vision first {r_vis / r_step_j:.1f}x)")
    print(json.dumps({"benchmark": "train_speed", "model": "simplecnn", "batch_size": B,
                      "image_size": list(ds.image_size), "threads": torch.get_num_threads(),
                      "loader_samples_per_s": r_load, "jitter_samples_per_s": r_jit,
                      "train_samples_per_s": r_step, "train_with_jitter_samples_per_s": r_step_j,
                      "loader_over_train": r_load / r_step_j,
                      "tipnet_train_samples_per_s": r_tip, "tipnet_over_simplecnn": r_tip / r_step_j,
                      "tipnet_vision_first_samples_per_s": r_vis,
                      "tipnet_vision_first_over_simplecnn": r_vis / r_step_j}))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
