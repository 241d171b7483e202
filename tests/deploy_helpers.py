"""Shared by the deployment tests: real model folders (fixed-seed random weights, normalisation
statistics measured on the frames) and H.264 clips of moving-target frames written with PyAV."""

from __future__ import annotations

import hashlib
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import torch

from tipsense.data.preprocess import to_unit_float
from tipsense.models import build_model, save_model
from tipsense.prepare.reduce import RESIZE_NAME, resize_frame

from session_cache import built_once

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


def encode_clip(path: Path, frames: np.ndarray, *, fps: int = FPS, t0: float = 0.5, times=None) -> Path:
    """H.264 MP4 with each frame's pts = t0 + i / fps (or ``times[i]``; host-clock seconds), as the rig writes."""
    h, w = frames.shape[1:3]
    times = t0 + np.arange(len(frames)) / fps if times is None else np.asarray(times, np.float64)
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.time_base = s.codec_context.time_base = Fraction(1, 90000)
        # one encoder thread, as the rig's writer (tipsense.io.videowrite): the same bytes on a
        # machine of any core count
        s.options = {"crf": "18", "preset": "ultrafast", "threads": "1"}
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts, f.time_base = round(times[i] * 90000), s.time_base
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


def _name(study: Path) -> str:
    """A folder name for what is made from ``study``: the same for every worker that passes the same
    folder (the shared tiny study), another for any other folder."""
    return f"{study.name}-{hashlib.sha1(str(study.resolve()).encode()).hexdigest()[:12]}"


def prepared_dataset(tmp_path_factory, study: Path) -> Path:
    """The study through `prepare` (colour cache at 64x64, luma cache 40x30), once per test session."""
    from tipsense.prepare.build import prepare_dataset

    def prepare(folder: Path) -> None:
        prepare_dataset([study], folder / "dataset", size=INPUT, progress=False, threads=1)

    return built_once(tmp_path_factory, f"prepared-{_name(study)}", prepare) / "dataset"


def trained_run(tmp_path_factory, study: Path) -> Path:
    """A model trained for a few epochs on the study (prepared at 64x64), made once per test session
    and shared by the deployment tests that need a model that has learned."""
    from tipsense.learn.train import train

    def fit(folder: Path) -> None:
        train(prepared_dataset(tmp_path_factory, study), folder / "run", model="simplecnnmini", split="frame",
              jitter=0.0, epochs=8, seed=0, device="cpu", progress=False)

    return built_once(tmp_path_factory, f"simplecnnmini-{_name(study)}", fit) / "run"


def trained_tipnet(tmp_path_factory, study: Path) -> Path:
    """TipNet as ``train`` makes it by default (both cameras, the servo history, GRU, orientation),
    trained on the study once per test session (about 20 s on one core). The frame split, as for ``trained_run``: each of the three
    takes is another simulated finger build, and a model that saw one build cannot be asked to
    track another after a few seconds of training; the test frames' labels are never trained on."""
    from tipsense.learn.train import train

    def fit(folder: Path) -> None:
        train(prepared_dataset(tmp_path_factory, study), folder / "run", model="tipnet", split="frame",
              epochs=TIPNET_EPOCHS, seed=0, device="cpu", progress=False)

    return built_once(tmp_path_factory, f"tipnet-{_name(study)}", fit) / "run"


# ------------------------------------------------------------------------------------ TipNet
TIPNET_INPUT = (40, 30)  # luma of a 160x120 camera reduced by 4, as prepare caches it
TIPNET_EPOCHS = 30


def luma_clip(path: Path, size: tuple[int, int] = TIPNET_INPUT) -> np.ndarray:
    """(n, h, w) uint8: the clip's decoded frames through TipNet's preprocessing (the box-reduced luma plane)."""
    from tipsense.prepare.reduce import luma_small

    with av.open(str(path)) as c:
        return np.stack([luma_small(f, size) for f in c.decode(video=0)])


def make_tipnet_folder(run: Path, luma: np.ndarray, *, cameras: tuple[str, ...] = ("cam0", "cam1"), servo: bool = True,
                       temporal: str = "gru", orientation: bool = True, seed: int = 0,
                       servo_history: bool = False) -> Path:
    """A real TipNet model folder as ``train_seq.fit`` writes it: fixed-seed weights, image statistics
    of ``luma`` ((n, h, w) uint8 grey frames), servo statistics of a 0..80 degree sweep (with
    ``servo_history``, of its features, per column)."""
    from tipsense.data.servo_history import servo_history_features
    from tipsense.prepare.reduce import LUMA_NAME

    run.mkdir(parents=True, exist_ok=True)
    h, w = luma.shape[1:]
    arch = {"cameras": len(cameras), "servo": servo, "temporal": temporal, "orientation": orientation,
            "servo_history": servo_history}
    torch.manual_seed(seed)
    net = build_model("tipnet", input_size=(w, h), **arch)
    px = luma.astype(np.float64) / 255.0
    stats = {"image_mean": float(px.mean()), "image_std": float(px.std()), "target_mean": [5.0, 0.0, 95.0],
             "target_std": [12.0, 0.5, 6.0], "servo_mean": 40.0, "servo_std": 23.0}
    if servo_history:
        t = np.arange(300) / 30.0
        feats = servo_history_features(t, 40.0 - 40.0 * np.cos(t))
        stats["servo_mean"], stats["servo_std"] = feats.mean(0).tolist(), np.maximum(feats.std(0), 1e-3).tolist()
    net.set_statistics(**stats)
    meta = {
        "architecture": "tipnet",
        "arch": dict(net.options),  # every option, defaults included, as train_seq.fit records them
        "input": {"width": w, "height": h, "camera": cameras[0], "cameras": list(cameras), "format": "gray",
                  "resize": LUMA_NAME, "factor": 4},
        "normalization": {"mean": [stats["image_mean"]], "std": [stats["image_std"]]},
        "servo": {"used": servo, "mean_deg": stats["servo_mean"], "std_deg": stats["servo_std"]},
        "targets": {"names": ["x", "y", "z"], "units": "mm", "mean": stats["target_mean"], "std": stats["target_std"],
                    "orientation": "rotation matrix from 6D (Gram-Schmidt)" if orientation else None},
        "state": {"size": net.hidden, "temporal": temporal},
        "config": {"model": "tipnet", "seed": seed, "note": "random weights for deployment tests"},
    }
    save_model(run, net.eval(), meta)
    return run
