"""Where a TipNet run's test error comes from: per unseen take, the Euclidean MSE of the fused
estimate (image features, the servo's recent past and the state), of the camera-only estimate and
of the gated mix the run reports, the gate's median per axis and the share of frames the network
read (over the take's labelled frames: where a frame was dropped, its camera-only estimate is the
learned no-image vector's); then the test MSE with the novelty drop limit at each of
``--drop-factors`` times the calibrated novelty limit (1: frames above the limit are dropped and
coasted through, as before 2026-12-25; today's default is 5).

    python benchmarks/estimate_parts.py RUN [--data DATASET] [--drop-factors 1,3,5,inf] [--threads 1]

Prints a line per take and factor, then one JSON line. Nothing is retrained and the run's files are
not written: the limits are changed in memory only.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from tipsense.data import dataset as D
from tipsense.data import sequences as S
from tipsense.data.validity import Validity
from tipsense.learn.rollout import take_outputs
from tipsense.learn.uncertainty import take_reasons
from tipsense.models import load_model


def _take_parts(model, seq, tk, sel, validity) -> dict:
    reason = take_reasons(seq, tk, validity)
    outs = list(take_outputs(model, seq, tk, torch.device("cpu"), valid=reason == "",
                             coast_limit=validity.coasting.max_frames))
    cat = lambda get: np.concatenate([get(o)[0].numpy() for o in outs]).astype(np.float64)  # noqa: E731
    pos, read = cat(lambda o: o.pos), cat(lambda o: o.used) > 0.5
    mse = lambda p: float(np.square(p[sel] - tk.xyz[sel]).sum(1).mean())  # noqa: E731
    row = {"condition": tk.condition, "gated": mse(pos), "read": float(read[sel].mean())}
    if outs[0].experts is not None:  # fusion "gated": (n, 2, 3) standardised fused and camera-only positions
        ex = cat(lambda o: o.experts) * model.target_std.numpy() + model.target_mean.numpy()
        fused, camera = ex[:, 0], ex[:, 1]
        gate = np.abs(pos - fused) / np.maximum(np.abs(camera - fused), 1e-6)
        row.update(fused=mse(fused), camera=mse(camera),
                   gate=np.median(gate[sel & read], 0).tolist() if (sel & read).any() else None)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--data", type=Path, help="dataset (default: the one the run was trained on)")
    ap.add_argument("--drop-factors", default="1,3,5,inf")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model, meta = load_model(a.run)
    model.eval()
    data = a.data or Path(meta["dataset"]["path"])
    seq = S.open_sequences(data, meta["input"].get("cameras", ["cam0"]))
    split = D.read_split(a.run / "split.json")
    validity = Validity.from_meta(meta, a.run / "model.json")
    tests = [(tk, tk.ok & S.part_mask(tk, split, "test")) for tk in (seq.takes[t] for t in seq.trajectories)]
    tests = [(tk, sel) for tk, sel in tests if sel.any()]
    takes = {}
    for tk, sel in tests:
        takes[tk.id] = _take_parts(model, seq, tk, sel, validity)
        print(tk.id, json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in takes[tk.id].items()}))
    by_factor = {}
    for f in (float(x) for x in a.drop_factors.split(",")):
        drop = validity.novelty_limit * f if math.isfinite(f) else 1e30
        with torch.no_grad():
            model.novelty_drop.fill_(min(drop, 1e30))
        v = replace(validity, novelty_drop=drop)
        sse = n = 0.0
        for tk, sel in tests:
            r = _take_parts(model, seq, tk, sel, v)
            sse, n = sse + r["gated"] * sel.sum(), n + sel.sum()
        by_factor[str(f)] = float(sse / n)
        print(f"drop at {f} x the novelty limit: test MSE {by_factor[str(f)]:.1f} mm²")
    print(json.dumps({"benchmark": "estimate_parts", "run": str(a.run), "novelty_limit": validity.novelty_limit,
                      "takes": takes, "test_mse_by_drop_factor": by_factor}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
