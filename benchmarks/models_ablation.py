"""TipNet's design choices, measured: each variant trained on the same dataset and split, scored on
the unseen test trajectories, beside SimpleCNN (the seed's recipe) and the non-vision baselines.

    python benchmarks/models_ablation.py --data DATASET [--epochs 30] [--variants default,no-servo,...]
                                         [--out DIR] [--simplecnn-epochs 12]

Prints a markdown table (the one in docs/models.md) and one JSON line last with every row. Run
folders go under --out (default: a temporary folder). Training is the costly part: on 2 CPU cores
each TipNet variant takes a few minutes on the demo's study, SimpleCNN about as long as all of them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

from tipsense.learn.baselines import evaluate_baseline
from tipsense.learn.evaluate import evaluate_run
from tipsense.learn.train import train

# name -> train() keyword arguments on top of the default TipNet
VARIANTS: dict[str, dict] = {
    "default": {},
    "no-servo": {"servo": False},
    "one-camera": {"cameras": ["cam0"]},
    "no-temporal": {"temporal": "none"},
    "conv-stem-60x45": {"arch": {"stem": "conv", "pool": 2, "widths": [8, 16, 32], "strides": [2, 2, 2]}},
    "narrow-8-16-32": {"arch": {"widths": [8, 16, 32]}},
}


def _row(name: str, r: dict, seconds: float | None) -> dict:
    return {"name": name, "mse_mm2": r["mse_mm2"], "mse_sum_mm2": r["mse_sum_mm2"], "euclid_mm": r["euclid_mm"],
            "orientation_deg": (r.get("orientation_deg") or {}).get("mean"), "n_frames": r["n_frames"],
            "train_seconds": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset folder written by `tipsense prepare`")
    ap.add_argument("--epochs", type=int, default=30, help="maximum epochs per TipNet variant")
    ap.add_argument("--simplecnn-epochs", type=int, default=12, help="SimpleCNN's epochs (the demo's; 0 skips it)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of: " + ", ".join(VARIANTS))
    ap.add_argument("--split", default="trajectory", help="trajectory or time")
    ap.add_argument("--out", type=Path, default=None, help="folder for the run folders (default: temporary)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    tmp = tempfile.TemporaryDirectory() if a.out is None else None
    root = Path(tmp.name) if tmp else a.out
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in [v.strip() for v in a.variants.split(",") if v.strip()]:
        if name not in VARIANTS:
            sys.exit(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
        t0 = time.perf_counter()
        # from a random image path: the shipped one fits the default's trunk alone
        train(a.data, root / name, model="tipnet", split=a.split, epochs=a.epochs, patience=8, progress=False,
              image_path_init="random", **VARIANTS[name])
        rows.append(_row(f"tipnet {name}", evaluate_run(root / name), time.perf_counter() - t0))
        print(f"done: {rows[-1]['name']}: {rows[-1]['mse_sum_mm2']:.2f} mm²", file=sys.stderr, flush=True)
    if a.simplecnn_epochs > 0:
        t0 = time.perf_counter()
        train(a.data, root / "simplecnn", model="simplecnn", split=a.split, epochs=a.simplecnn_epochs,
              jitter=0.2, normalize=True, progress=False)
        rows.append(_row("simplecnn (seed recipe)", evaluate_run(root / "simplecnn"), time.perf_counter() - t0))
    for method in ("mean", "servo", "servo-history"):
        rows.append(_row(f"baseline {method}", evaluate_baseline(method, a.data, split=a.split), None))
    print("| model | MSE x | MSE y | MSE z | Euclidean MSE (sum) | mean error mm | p95 mm | orientation ° | train s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        m, e = r["mse_mm2"], r["euclid_mm"]
        ori = "" if r["orientation_deg"] is None else f"{r['orientation_deg']:.2f}"
        secs = "" if r["train_seconds"] is None else f"{r['train_seconds']:.0f}"
        print(f"| {r['name']} | {m['x']:.3f} | {m['y']:.4f} | {m['z']:.3f} | {r['mse_sum_mm2']:.2f} | "
              f"{e['mean']:.2f} | {e['p95']:.2f} | {ori} | {secs} |")
    print(json.dumps({"benchmark": "models_ablation", "data": str(a.data), "split": a.split, "epochs": a.epochs,
                      "rows": rows}))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
