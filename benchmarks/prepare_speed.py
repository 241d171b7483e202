"""Camera frames prepared per second on one core (decode, resize, cache, sync, labels) at 480x360.

Simulates a small study at 480x360 (not timed), then times `prepare_dataset` with one decoder
thread twice: a cold run (the first in the process, paying one-off library imports, about a
second) and a warm run (what each further session costs in a large study). Prints
human-readable lines, then one JSON line last; the target applies to the warm rate.

    .venv/bin/python benchmarks/prepare_speed.py [--sessions 2] [--seconds 8]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

TARGET_FPS = 500.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=2, help="simulated sessions")
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds of motion per session")
    ap.add_argument("--size", default="224x224", help="cache size WxH")
    args = ap.parse_args()
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    except (AttributeError, OSError):
        pass
    from tipsense.prepare.build import prepare_dataset
    from tipsense.sim.study import simulate_study

    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        study = Path(tmp) / "study"
        simulate_study(study, trajectories=args.sessions, seconds=args.seconds, size=(480, 360), progress=False)
        seconds = {}
        for run in ("cold", "warm"):
            t0 = time.perf_counter()
            summary = prepare_dataset([study], Path(tmp) / f"ds_{run}", size=(w, h), progress=False, threads=1)
            seconds[run] = time.perf_counter() - t0
    n = summary["frames"]["total"]
    fps = {run: n / dt for run, dt in seconds.items()}
    print(f"prepared {n} camera frames (480x360 -> {w}x{h}) from {args.sessions} sessions on one core: "
          f"cold {seconds['cold']:.2f} s ({fps['cold']:.0f} frames/s), warm {seconds['warm']:.2f} s")
    print(f"{fps['warm']:.0f} frames/s warm (target {TARGET_FPS:.0f}: {'met' if fps['warm'] >= TARGET_FPS else 'NOT met'})")
    print(json.dumps({"benchmark": "prepare_speed", "frames": n, "seconds": seconds["warm"], "frames_per_s": fps["warm"],
                      "cold_seconds": seconds["cold"], "cold_frames_per_s": fps["cold"], "source_size": [480, 360],
                      "cache_size": [w, h], "cores": 1, "target_frames_per_s": TARGET_FPS}))


if __name__ == "__main__":
    main()
