"""How fast the readers are on one core: video decode to RGB at 480x360 (target >= 1000 frames/s)
and a 10-minute 60 Hz Motive CSV (target well under a second). Human lines, then one JSON line.

Run: taskset -c 0 .venv/bin/python benchmarks/io_speed.py [--frames 900]
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from tipsense.io.motive import read_motive
from tipsense.io.video import open_video

SAMPLE = Path(__file__).resolve().parents[1] / "tests" / "data" / "motive" / "neuma-script__pool-experiment__optitrack.csv"


def make_video(path: Path, n: int, w: int = 480, h: int = 360, fps: int = 30, *, preset: str = "veryfast", noise: float = 6.0) -> None:
    """A textured, moving scene (smooth content plus noise) so the decoder does real work."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    c = av.open(str(path), "w")
    s = c.add_stream("libx264", rate=fps)
    s.width, s.height, s.pix_fmt = w, h, "yuv420p"
    s.time_base = s.codec_context.time_base = Fraction(1, 90000)
    s.options = {"crf": "20", "preset": preset}
    for i in range(n):
        base = 128 + 80 * np.sin((xx + 3 * i) / 23.0) * np.cos((yy - 2 * i) / 31.0)
        img = np.clip(base[..., None] + rng.normal(0, noise, (h, w, 1)) + [0, 10, -10], 0, 255).astype(np.uint8)
        f = av.VideoFrame.from_ndarray(img, format="rgb24")
        f.pts = round(i / fps * 90000)
        f.time_base = s.time_base
        for p in s.encode(f):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()


def time_decode(path: Path, threads: int | None, fmt: str = "rgb24") -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    for _, _, img in open_video(path, threads=threads).frames(fmt=fmt):
        n += 1
    return time.perf_counter() - t0, n


def make_long_csv(path: Path, rows: int) -> None:
    with SAMPLE.open(newline="") as f:
        all_rows = list(csv.reader(f))
    head, data = all_rows[:7], all_rows[7:]
    head[0][head[0].index("Capture Frame Rate") + 1] = "60.000000"
    head[0][head[0].index("Export Frame Rate") + 1] = "60.000000"
    with path.open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\r\n")
        w.writerows(head)
        w.writerows([str(i), f"{i / 60:.6f}", *data[i % len(data)][2:]] for i in range(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=900, help="frames in the 480x360 test video")
    args = ap.parse_args()
    out: dict = {"benchmark": "io_speed"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # "rig": the simulator's encoder settings (libx264 ultrafast, crf 20), mild sensor noise;
        # "hard": CABAC + B-frames and heavy noise (~4 Mbit/s), a worst case for the decoder.
        for content, preset, noise in (("rig", "ultrafast", 2.0), ("hard", "veryfast", 6.0)):
            video = tmp / f"{content}.mp4"
            make_video(video, args.frames, preset=preset, noise=noise)
            mbps = video.stat().st_size * 8 / (args.frames / 30) / 1e6
            time_decode(video, 1)  # warm-up: page cache, codec init, swscale context
            for label, threads, fmt in (("rgb24, threads=1", 1, "rgb24"), ("gray, threads=1", 1, "gray"), ("rgb24, threads=auto", None, "rgb24")):
                dt, n = time_decode(video, threads, fmt)
                print(f"decode 480x360 {content} ({mbps:.1f} Mbit/s) {label}: {n} frames in {dt:.3f} s = {n / dt:.0f} frames/s")
                out[f"{content}_fps_{fmt}_{'1thread' if threads == 1 else 'auto'}"] = n / dt
            out[f"{content}_mbps"] = mbps

        csv_path = tmp / "long.csv"
        make_long_csv(csv_path, 36000)
        read_motive(csv_path)  # warm-up: imports
        best = min(_timed(read_motive, csv_path) for _ in range(3))
        mb = csv_path.stat().st_size / 1e6
        print(f"read_motive 60 Hz x 10 min (36000 rows, 5 rigid bodies, {mb:.1f} MB): {best:.3f} s")
        out["motive_36000_rows_s"] = best
    print(json.dumps(out))


def _timed(fn, *a) -> float:
    t0 = time.perf_counter()
    fn(*a)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
