"""Training speed of SimpleCNN on this machine, and the data loader's own rate measured alone.

    python benchmarks/train_speed.py [--data DATASET] [--batches 8] [--threads N]

Without --data it writes a 224x224 synthetic dataset (tests/synthetic_dataset.py) to a temporary
folder. Prints human-readable lines, then one JSON line with samples/s of: the loader alone
(memmap gather + to_unit_float + normalize), ColorJitter alone, a training step without and with
jitter, and the loader/step ratio (how far the loader is from being the bottleneck).
"""

from __future__ import annotations

import argparse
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

from tipsense import data as D  # noqa: E402
from tipsense.models import build_model  # noqa: E402
from tipsense.preprocess import normalize, to_unit_float  # noqa: E402
from tipsense.train import _jitter, make_jitter  # noqa: E402


def rate(fn, n_batches: int, batch_size: int) -> float:
    fn(0)  # warm-up
    t = time.perf_counter()
    for i in range(n_batches):
        fn(i + 1)
    return n_batches * batch_size / (time.perf_counter() - t)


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
        a.data = write_synthetic_dataset(Path(tmp.name) / "ds", trajectories=4, frames=80, size=(224, 224),
                                         cameras=("cam0",))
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

    aug = make_jitter(0.2)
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

    r_load = rate(load, a.batches * 4, B)
    r_jit = rate(jit, a.batches, B)
    r_step = rate(step, a.batches, B)
    r_step_j = rate(lambda i: step(i, True), a.batches, B)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, images {ds.image_size[0]}x{ds.image_size[1]}, batch {B}")
    print(f"loader alone (memmap gather + to_unit_float + normalize): {r_load:9.0f} samples/s")
    print(f"ColorJitter 0.2 alone (kornia, CPU):                      {r_jit:9.0f} samples/s")
    print(f"SimpleCNN train step, no jitter:                           {r_step:9.1f} samples/s")
    print(f"SimpleCNN train step, with jitter (the recipe):            {r_step_j:9.1f} samples/s")
    print(f"loader / train step: {r_load / r_step_j:.0f}x")
    print(json.dumps({"benchmark": "train_speed", "model": "simplecnn", "batch_size": B,
                      "image_size": list(ds.image_size), "threads": torch.get_num_threads(),
                      "loader_samples_per_s": r_load, "jitter_samples_per_s": r_jit,
                      "train_samples_per_s": r_step, "train_with_jitter_samples_per_s": r_step_j,
                      "loader_over_train": r_load / r_step_j}))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
