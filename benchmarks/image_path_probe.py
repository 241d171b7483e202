"""What holds the image path back, measured outside TipNet's training: per-frame, vision-only
regressors on TipNet's own input (the luma cache, 120x90 grey, cam0), trained alike on the train
takes of one trajectory split and scored on its test takes.

    python benchmarks/image_path_probe.py --data DATASET [--arch softargmax,seedlike-narrow,...]
                                          [--seeds 0,1,2] [--epochs 10]
    python benchmarks/image_path_probe.py --data DATASET --arch seedlike --input 224 [--seeds 0]
    python benchmarks/image_path_probe.py --data DATASET --simplecnn-grey [--seeds 0]

Architectures (``--arch``):
- ``softargmax``: TipNet's former trunk (4x4 patch stem 16, 3x3 stride-2 32, 3x3 32) and its
  16-keypoint soft-argmax head with the channel means;
- ``seedlike``: the seed's SimpleCNN shape at 120x90 (5x5 stride-2 stem, 16/32/64 channels, a 2x2
  max after every layer, fully connected head of 128); ``seedlike-narrow``: 8/16/32 channels;
- ``seedlike-stride``: the same with stride-2 convolutions in place of the maxes;
- ``seedlike-avg``: with 2x2 averages in place of the maxes;
- ``seedlike-softargmax``: the seed-like trunk with the soft-argmax head.

``--input 224`` feeds the probes SimpleCNN's own input instead: the dataset's 224x224 image cache
(cam0, the seed's antialiased resize of the whole 480x360 frame), as grey. Same probe, same recipe:
does the image path need SimpleCNN's pixels or SimpleCNN's training?

``--simplecnn-grey`` trains the seed's SimpleCNN with its own recipe (tipsense.learn.train) once on the
colour frames and once on their luma copied to three channels: does SimpleCNN read colour?

Adam 1e-3, batches of 32 frames, per-image brightness and contrast jitter 0.2, targets
standardised; no early stopping (the last epoch is reported, and the mean of the last five, because
single epochs move by 2x on two test takes). Prints one line per run and one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tipsense.data import dataset as D
from tipsense.data.sequences import open_sequences, read_luma
from tipsense.models.tipnet_parts import SpatialSoftArgmax, conv_layer


class Probe(nn.Module):
    """A trunk and a head over one grey frame -> (x, y, z) standardised."""

    def __init__(self, arch: str, hw: tuple[int, int]):
        super().__init__()
        layers: list[nn.Module] = []
        if arch == "softargmax":
            layers = [nn.Conv2d(1, 16, 4, 4, bias=False), nn.BatchNorm2d(16), nn.ReLU(inplace=True),
                      conv_layer(16, 32, 3, 2), conv_layer(32, 32, 3, 1)]
            c, head = 32, "softargmax"
        else:
            widths = (8, 16, 32) if arch == "seedlike-narrow" else (16, 32, 64)
            down = {"seedlike-stride": "stride", "seedlike-avg": "avg"}.get(arch, "max")
            head = "softargmax" if arch == "seedlike-softargmax" else "fc"
            c = 1
            for i, w in enumerate(widths):
                stride = 2 if i == 0 or down == "stride" else 1
                layers.append(conv_layer(c, w, 5 if i == 0 else 3, stride))
                if down != "stride":
                    layers.append(nn.MaxPool2d(2) if down == "max" else nn.AvgPool2d(2))
                c = w
        self.trunk = nn.Sequential(*layers)
        shape = self.trunk(torch.zeros(1, 1, *hw)).shape
        self.kind = head
        if head == "fc":
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(shape.numel(), 128), nn.ReLU(inplace=True), nn.Linear(128, 3))
        else:
            self.keypoints = SpatialSoftArgmax(c, 16, tuple(shape[-2:]))
            self.head = nn.Sequential(nn.Linear(32 + c, 64), nn.ReLU(inplace=True), nn.Linear(64, 64),
                                      nn.ReLU(inplace=True), nn.Linear(64, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.trunk(x)
        if self.kind == "fc":
            return self.head(f)
        return self.head(torch.cat([self.keypoints(f), f.mean((2, 3))], 1))


ARCHS = ("softargmax", "seedlike", "seedlike-narrow", "seedlike-stride", "seedlike-avg", "seedlike-softargmax")


def _frames(seq, split: dict, part: str):
    xs, ys, conds = [], [], []
    for tid in map(str, split[part]):
        tk = seq.takes[tid]
        xs.append(read_luma(seq, tk.luma_index[tk.ok, 0]))
        ys.append(tk.xyz[tk.ok])
        conds += [tk.condition] * int(tk.ok.sum())
    return np.concatenate(xs), np.concatenate(ys), np.array(conds)


def _grey(im: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colour -> (...) uint8 luma (BT.601 weights)."""
    y = im.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return np.clip(np.rint(y), 0, 255).astype(np.uint8)


def _frames_224(ds, split: dict, part: str):
    """SimpleCNN's input instead: the dataset's 224x224 image cache (cam0), as grey."""
    rows = D.split_rows(ds, split, part)
    grey = np.empty((len(rows), *ds.images.shape[1:3]), np.uint8)
    for i in range(0, len(rows), 1024):
        grey[i:i + 1024] = _grey(ds.read_images(rows[i:i + 1024]))
    f = ds.frames.iloc[rows]
    conds = f["condition"].fillna("").to_numpy() if "condition" in f else np.array([""] * len(rows))
    return grey, f[["x", "y", "z"]].to_numpy(np.float64), conds


def probe(data: Path, arch: str, seed: int, epochs: int, source: str = "luma") -> dict:
    torch.manual_seed(seed)
    ds = D.open_dataset(data)
    split = D.make_split(ds, "trajectory", seed=seed)  # the split `train --seed` makes
    if source == "luma":
        seq = open_sequences(data, cameras=("cam0",))
        x_tr, y_tr, _ = _frames(seq, split, "train")
        x_te, y_te, c_te = _frames(seq, split, "test")
    else:
        x_tr, y_tr, _ = _frames_224(ds, split, "train")
        x_te, y_te, c_te = _frames_224(ds, split, "test")
    ym, ys = y_tr.mean(0), y_tr.std(0)
    pm, ps = x_tr.mean() / 255, x_tr.std() / 255
    net = Probe(arch, x_tr.shape[1:])
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    target = torch.from_numpy((y_tr - ym) / ys).float()
    hist = []
    for _ in range(epochs):
        net.train()
        perm = torch.randperm(len(x_tr))
        for i in range(0, len(perm) - 31, 32):
            b = perm[i:i + 32]
            x = torch.from_numpy(x_tr[b.numpy()]).float()[:, None] / 255
            gain = 1 + (torch.rand(len(b), 1, 1, 1) * 0.4 - 0.2)
            contrast = 1 + (torch.rand(len(b), 1, 1, 1) * 0.4 - 0.2)
            x = (x * gain).clamp(0, 1)
            mu = x.mean((1, 2, 3), keepdim=True)
            x = ((x - mu) * contrast + mu).clamp(0, 1)
            loss = F.mse_loss(net((x - pm) / ps), target[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            pred = np.concatenate([net((torch.from_numpy(x_te[i:i + 256]).float()[:, None] / 255 - pm) / ps).numpy()
                                   for i in range(0, len(x_te), 256)]) * ys + ym
        err2 = ((pred - y_te) ** 2).sum(1)
        hist.append(float(err2.mean()))
    return {"arch": arch, "input": source, "seed": seed, "mse_sum_mm2": hist[-1], "mean_last5": float(np.mean(hist[-5:])),
            "by_condition": {c: float(err2[c_te == c].mean()) for c in np.unique(c_te)}, "per_epoch": hist}


def simplecnn_grey(data: Path, seed: int, out: Path) -> list[dict]:
    """SimpleCNN's seed recipe (as the demo trains it) on colour frames, then on their luma."""
    from tipsense.learn.evaluate import evaluate_run
    from tipsense.learn.train import train

    rows = []
    colour_reader = D.Dataset.read_images

    def grey_reader(self, rows_):
        return np.repeat(_grey(colour_reader(self, rows_))[..., None], 3, axis=-1)

    for name, reader in (("simplecnn-rgb", colour_reader), ("simplecnn-grey", grey_reader)):
        D.Dataset.read_images = reader
        try:
            run = out / f"{name}_seed{seed}"
            train(data, run, model="simplecnn", split="trajectory", jitter=0.2, normalize=True, epochs=8, seed=seed,
                  progress=False)
            r = evaluate_run(run)
        finally:
            D.Dataset.read_images = colour_reader
        rows.append({"arch": name, "seed": seed, "mse_sum_mm2": r["mse_sum_mm2"],
                     "by_condition": {c: m["mse_sum_mm2"] for c, m in r.get("by_condition", {}).items()}})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--arch", default=",".join(ARCHS))
    ap.add_argument("--seeds", default="0", help="comma-separated split and initialisation seeds")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--input", choices=("luma", "224"), default="luma",
                    help="TipNet's luma cache (120x90) or SimpleCNN's 224x224 image cache as grey")
    ap.add_argument("--simplecnn-grey", action="store_true", help="SimpleCNN on colour against luma instead")
    args = ap.parse_args(argv)
    seeds = [int(v) for v in args.seeds.split(",")]
    rows = []
    if args.simplecnn_grey:
        with tempfile.TemporaryDirectory(prefix="tipsense-probe-") as tmp:
            for seed in seeds:
                rows += simplecnn_grey(args.data, seed, Path(tmp))
    else:
        archs = args.arch.split(",")
        unknown = [a for a in archs if a not in ARCHS]
        if unknown:
            ap.error(f"unknown arch {unknown[0]!r}; choose from {', '.join(ARCHS)}")
        for seed in seeds:
            for arch in archs:
                t0 = time.perf_counter()
                rows.append(probe(args.data, arch, seed, args.epochs, args.input) | {"seconds": round(time.perf_counter() - t0, 1)})
    for r in rows:
        print(f"seed {r['seed']} {r['arch']:20s} {r['mse_sum_mm2']:8.1f} mm²"
              + (f" (last five epochs {r['mean_last5']:.1f})" if "mean_last5" in r else "") + "  "
              + "  ".join(f"{c} {v:.1f}" for c, v in r["by_condition"].items()), flush=True)
    print(json.dumps({"benchmark": "image_path_probe", "data": str(args.data), "seeds": seeds, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
