"""What TipNet's gate does on unseen takes: per test take of trained runs (fusion "gated"), the
Euclidean MSE of the output, of the fused estimate (cameras + servo history + the recent past) and
of the camera-only one, and the mean gate per axis (0: the fused estimate, 1: the camera's).

    python benchmarks/gate_experts.py RUN [RUN ...] [--data DATASET]

Each take runs whole, from a zero state, as evaluation runs it. A run written before the gate
existed is reported as such. Prints one line per take and one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from tipsense import sequences as S
from tipsense.data import read_split
from tipsense.gate_fit import take_experts
from tipsense.models.registry import load_model


def run_rows(run: Path, data: Path | None) -> list[dict]:
    net, meta = load_model(run)
    if not getattr(net, "gated", False):
        print(f"{run}: no gate (fusion {meta['arch'].get('fusion', 'single')!r})")
        return []
    dataset = data or Path(meta["dataset"]["path"])
    seq = S.open_sequences(dataset, tuple(meta["input"]["cameras"]))
    split = read_split(run / "split.json")
    std, mean = net.target_std.numpy(), net.target_mean.numpy()
    rows = []
    for tid in map(str, split["test"]):
        tk = seq.takes[tid]
        experts, used = take_experts(net, seq, tk, torch.device("cpu"))
        with torch.no_grad():
            mixed, gate = net.mix(experts[:, 0], experts[:, 1], used)
        keep = tk.ok & np.isfinite(tk.xyz).all(axis=1)

        def mse(standardised: torch.Tensor) -> float:
            mm = standardised.numpy()[keep] * std + mean
            return float(((mm - tk.xyz[keep]) ** 2).sum(axis=1).mean())

        row = {"run": str(run), "take": tid, "condition": tk.condition, "frames": int(keep.sum()),
               "output_mse_mm2": mse(mixed), "fused_mse_mm2": mse(experts[:, 0]),
               "camera_mse_mm2": mse(experts[:, 1]),
               "mean_gate": [float(v) for v in gate.numpy()[keep & (used.numpy() > 0)].mean(axis=0)]}
        print(f"{run.name} {tid} {tk.condition:8s} output {row['output_mse_mm2']:7.1f}  fused {row['fused_mse_mm2']:7.1f}  "
              f"camera {row['camera_mse_mm2']:7.1f} mm²  gate x/y/z {' / '.join(f'{g:.2f}' for g in row['mean_gate'])}")
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--data", type=Path, default=None, help="the dataset (default: the one each run was trained on)")
    a = ap.parse_args(argv)
    rows = [row for run in a.runs for row in run_rows(run, a.data)]
    print(json.dumps({"benchmark": "gate_experts", "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
