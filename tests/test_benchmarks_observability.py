"""benchmarks/observability.py: both its learners find an axis where a camera's pictures show it
and nowhere else, it pairs the cameras' frames correctly, measures a prepared dataset given by
--data, and runs end to end on a tiny twin study."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.append(str(REPO / "benchmarks"))  # appended: its script names never shadow a package

from observability import AXES, FEATURE_SETS, PICTURE_SETS, observability  # noqa: E402

FPS = 30.0


def bar(rng, value: float, h: int, w: int) -> np.ndarray:
    """A noisy dark frame with a bright vertical bar whose column tells ``value`` (about -12..12)."""
    img = rng.integers(0, 40, (h, w)).astype(np.uint8)
    col = int(np.clip((value + 12) / 24 * (w - 4), 0, w - 4))
    img[:, col:col + 4] = 230
    return img


def write_dataset(root: Path, takes: int = 10, frames: int = 150, seed: int = 0) -> Path:
    """A dataset in the documented layout where cam0 shows y as a bright bar's column, cam1 shows
    z the same way, and x follows the servo angle; cam1's frames are stored in the opposite order,
    so only a pairing by time finds the frame cam1 took beside cam0's."""
    rng = np.random.default_rng(seed)
    h, w = 18, 48
    rows, cam0_images, cam1_images = [], [], []
    for k in range(takes):
        t = 1.0 + np.arange(frames) / FPS
        servo = 40 * np.sin(2 * np.pi * (t / rng.uniform(3, 6)) + rng.uniform(0, 6))
        # every take sweeps the whole range of y and z, each at its own pace: the unseen takes hold
        # no value the training takes never showed
        sweep = lambda: 10 * np.sin(2 * np.pi * t / rng.uniform(1.5, 4.5) + rng.uniform(0, 6))  # noqa: E731
        y, dz = sweep(), sweep()
        x = 1.5 * servo
        for i in range(frames):
            cam0_images.append(bar(rng, y[i], h, w))
            cam1_images.append(bar(rng, dz[i], h, w))
            for cam in ("cam0", "cam1"):
                rows.append({"trajectory": f"s{k:03d}", "camera": cam, "frame_index": i, "t": t[i], "x": x[i],
                             "y": y[i], "z": 100.0 + dz[i], "qx": 0.0, "qy": 0.0, "qz": 0.0, "qw": 1.0,
                             "servo_deg": servo[i], "valid": i > 2})
    frames_df = pd.DataFrame(rows)
    n0 = len(cam0_images)
    order = np.arange(len(cam1_images))[::-1]  # cam1's cache rows reversed: only the index ties them
    images = np.stack(cam0_images + [cam1_images[j] for j in order])
    cache = np.empty(len(frames_df), int)
    cam0_rows = np.flatnonzero(frames_df["camera"] == "cam0")
    cam1_rows = np.flatnonzero(frames_df["camera"] == "cam1")
    cache[cam0_rows] = np.arange(n0)
    cache[cam1_rows[order]] = n0 + np.arange(len(order))
    frames_df["cache_index"] = cache
    (root / "meta").mkdir(parents=True)
    (root / "cache").mkdir()
    (root / "meta" / "info.json").write_text(json.dumps({"schema": "tipsense.dataset/1", "fps": FPS}))
    frames_df.to_parquet(root / "frames.parquet", index=False)
    np.save(root / "cache" / "luma.npy", images)
    return root


NETWORK_ROWS = [f"{name}, network" for name in PICTURE_SETS]


def test_each_camera_recovers_the_axis_it_shows_and_not_the_others(tmp_path):
    r = observability(write_dataset(tmp_path / "ds"), seed=0, learners=("trees",))
    shares = r["shares"]
    assert set(shares) == set(FEATURE_SETS) and all(set(s) == set(AXES) for s in shares.values())
    assert shares["cam0"]["y"] < 0.3 and shares["cam0"]["z"] > 0.8  # cam0's bar is y
    assert shares["cam1"]["z"] < 0.3 and shares["cam1"]["y"] > 0.8  # cam1's bar is z, found by time
    assert shares["both"]["y"] < 0.3 and shares["both"]["z"] < 0.3
    assert shares["servo history"]["x"] < 0.2  # x follows the servo
    assert shares["servo history"]["y"] > 0.8
    assert shares["cam0"]["rot_z"] is None  # the synthetic tip never turns: nothing to recover
    assert r["frames"]["test"] > 0 and set(r["test_takes"]).isdisjoint(r["train_takes"])


def test_the_picture_network_reads_each_camera_at_full_resolution(tmp_path):
    shares = observability(write_dataset(tmp_path / "ds", takes=6, frames=100), seed=0, learners=("network",))["shares"]
    assert set(shares) == set(NETWORK_ROWS)
    assert shares["cam0, network"]["y"] < 0.3 and shares["cam0, network"]["z"] > 0.8
    assert shares["cam1, network"]["z"] < 0.3 and shares["cam1, network"]["y"] > 0.8
    assert shares["both, network"]["y"] < 0.3 and shares["both, network"]["z"] < 0.3


def test_a_prepared_dataset_is_measured_with_the_learners_asked(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ds = write_dataset(tmp_path / "ds", takes=5, frames=60)
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "observability.py"), "--data", str(ds),
                        "--out", str(tmp_path / "out"), "--learners", "trees", "--threads", "1"],
                       capture_output=True, text=True, env=env, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads(p.stdout.strip().splitlines()[-1])
    assert result["simulated"] is False and result["takes"] == 5 and set(result["shares"]) == set(FEATURE_SETS)
    assert "| servo history |" in (tmp_path / "out" / "observability.md").read_text()
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "observability.py"), "--data", str(tmp_path / "none"),
                        "--out", str(tmp_path / "out2")], capture_output=True, text=True, env=env, cwd=REPO)
    assert p.returncode != 0 and "frames.parquet" in p.stderr and not (tmp_path / "out2").exists()


@pytest.mark.slow
def test_tiny_twin_study_end_to_end(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "observability.py"), "--work", str(tmp_path),
                        "--quick", "--takes", "4", "--seconds", "2", "--threads", "1", "--learners", "trees"],
                       capture_output=True, text=True, env=env, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    result = json.loads(p.stdout.strip().splitlines()[-1])
    assert result["benchmark"] == "observability" and result["takes"] == 4
    for name in FEATURE_SETS:
        assert all(np.isfinite(result["shares"][name][a]) and result["shares"][name][a] >= 0 for a in AXES)
    md = (tmp_path / "observability.md").read_text()
    assert all(f"| {name} |" in md for name in FEATURE_SETS)


@pytest.mark.parametrize("missing", ["cam1", "servo_deg"])
def test_a_dataset_without_cam1_or_servo_is_refused_naming_the_file(tmp_path, missing):
    ds = write_dataset(tmp_path / "ds", takes=4, frames=20)
    frames = pd.read_parquet(ds / "frames.parquet")
    frames = frames[frames["camera"] != "cam1"] if missing == "cam1" else frames.drop(columns="servo_deg")
    frames.to_parquet(ds / "frames.parquet", index=False)
    with pytest.raises(SystemExit, match="frames.parquet"):
        observability(ds, seed=0)
