"""Latency of the live path at one thread: ONNX Runtime vs PyTorch eager (SimpleCNN by default) on
the same decoded frames of a simulated 480x360 H.264 clip, in one process, frame by frame
interleaved. Prints a per-stage table, then one JSON line whose "ratio" is torch / onnxruntime
(p50) for the decoded-frame-in, position-out path; "ratios" holds every stage.

    .venv/bin/python benchmarks/latency.py [--model simplecnn] [--frames 300]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from tipsense.bench import _random_model, compare_backends, machine, make_clip
from tipsense.models import MODELS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="simplecnn", help="architecture name (random weights) or model folder")
    ap.add_argument("--frames", type=int, default=300, help="frames timed per backend after the first call")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="tipsense-latency-") as tmp:
        clip, kind = make_clip(Path(tmp) / "clip")
        path = _random_model(args.model, Path(tmp), clip) if args.model in MODELS else Path(args.model)
        res = compare_backends(path, clip, n_frames=args.frames, threads=1)
    print(f"clip: {kind} 480x360 H.264; model {args.model}; 1 thread; {args.frames} frames, interleaved")
    print(f"{'backend':<12} | p50 ms: {'decode':>7} {'prep':>6} {'infer':>6} {'decoded->mm':>11} {'total':>6} | p95 total | fps")
    for b in ("torch", "onnxruntime"):
        p, q = res[b]["p50_ms"], res[b]["p95_ms"]
        print(f"{b:<12} |         {p['decode']:7.2f} {p['preprocess']:6.2f} {p['inference']:6.2f} "
              f"{p['estimate']:11.2f} {p['total']:6.2f} | {q['total']:9.2f} | {res[b]['fps']:.0f}")
    r = res["ratio"]
    print(f"ratio torch / onnxruntime (p50): decoded frame -> mm {r['estimate']}x, network {r['inference']}x, "
          f"preprocess {r['preprocess']}x, whole path incl. decode {r['total']}x")
    print(json.dumps({"benchmark": "latency", "model": args.model, "clip": kind, "threads": 1,
                      "ratio": r["estimate"], "ratios": r, "onnxruntime_fps": res["onnxruntime"]["fps"],
                      "target_fps": 30, "result": res, "machine": machine()}))


if __name__ == "__main__":
    main()
