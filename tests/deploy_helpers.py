"""Shared by the deployment tests: real model folders (fixed-seed random weights, normalisation
statistics measured on the frames) and H.264 clips of moving-target frames written with PyAV."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import torch

from tipsense.models import build_model, save_model
from tipsense.preprocess import RESIZE_NAME, resize_frame, to_unit_float

W, H, FPS = 160, 120, 30
INPUT = (64, 64)  # small, so the tests stay fast on 2 shared cores


def moving_frames(n: int, size: tuple[int, int] = (W, H), seed: int = 0) -> np.ndarray:
    """A bright disc circling on a dark, noisy background: the position is visible in every frame."""
    w, h = size
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        cx, cy = w / 2 + w / 4 * np.sin(i / 6), h / 2 + h / 4 * np.cos(i / 6)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (0.01 * w * h))
        img = 25 + 200 * blob[..., None] * np.array([1.0, 0.9, 0.8]) + rng.normal(0, 3, (h, w, 1))
        out[i] = img.clip(0, 255).astype(np.uint8)
    return out


def encode_clip(path: Path, frames: np.ndarray, *, fps: int = FPS, t0: float = 0.5) -> Path:
    """H.264 MP4 with each frame's pts = t0 + i / fps (host-clock seconds), as the rig writes."""
    h, w = frames.shape[1:3]
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.time_base = s.codec_context.time_base = Fraction(1, 90000)
        s.options = {"crf": "18", "preset": "ultrafast"}
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts, f.time_base = round((t0 + i / fps) * 90000), s.time_base
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def decode_clip(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def make_model_folder(
    run: Path, frames: np.ndarray, *, arch: str = "simplecnnmini", input_size: tuple[int, int] = INPUT, seed: int = 0
) -> Path:
    """A real model folder: fixed-seed weights, mean/std of ``frames`` at the input size."""
    run.mkdir(parents=True, exist_ok=True)
    x = to_unit_float(np.stack([resize_frame(f, input_size) for f in frames]))
    torch.manual_seed(seed)
    model = build_model(arch, input_size=input_size)
    meta = {
        "architecture": arch,
        "input": {"width": input_size[0], "height": input_size[1], "camera": "cam0", "resize": RESIZE_NAME},
        "normalization": {"mean": x.mean((0, 2, 3)).tolist(), "std": x.std((0, 2, 3)).tolist()},
        "targets": {"names": ["x", "y", "z"], "units": "mm", "mean": [1.0, -2.0, 110.0], "std": [8.0, 3.0, 4.0]},
        "config": {"model": arch, "seed": seed},
    }
    save_model(run, model, meta)
    return run


_TRAINED: dict[str, Path] = {}


def trained_run(tmp_path_factory, study: Path) -> Path:
    """A model trained for a few epochs on the tiny simulated study (prepared at 64x64), made once
    per test process and shared by the deployment tests that need a model that has learned."""
    key = str(study)
    if key not in _TRAINED:
        from tipsense.prepare.build import prepare_dataset
        from tipsense.train import train

        root = tmp_path_factory.mktemp("trained")
        prepare_dataset([study], root / "dataset", size=INPUT, progress=False, threads=1)
        train(root / "dataset", root / "run", model="simplecnnmini", split="frame", jitter=0.0, epochs=8,
              seed=0, device="cpu", progress=False)
        _TRAINED[key] = root / "run"
    return _TRAINED[key]
