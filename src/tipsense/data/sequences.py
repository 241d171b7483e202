"""Takes as sequences, for the temporal models (TipNet): every frame of the primary camera in time
order, the other cameras' frames paired to it, labels (position and orientation), the servo angle
and a mask of the frames a model may learn from.

A sample is the primary camera's frame and, for every other camera, the frame nearest in time on
that camera's own clock. A pair further apart than half a frame period is no pair: the sample is
invalid for a model that uses both cameras (its state is not updated there and no loss is taken),
exactly like a frame that ``prepare`` marked invalid (flash, gap). Invalid frames stay in the
sequence, so a window of consecutive samples is consecutive in time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import InputError
from ..fsutil import read_json
from ..prepare.reduce import LEGACY_LUMA_NAME
from .dataset import DATASET_SCHEMA

QUAT = ("qx", "qy", "qz", "qw")


@dataclass
class Take:
    """One trajectory of the primary camera, n frames in time order."""

    id: str
    t: np.ndarray  # (n,) host-clock time of the primary camera's frames, s
    luma_index: np.ndarray  # (n, cameras) rows of cache/luma.npy
    cache_index: np.ndarray  # (n,) the primary camera's rows of the colour cache (the frame split's ids)
    ok: np.ndarray  # (n,) bool: label valid and every camera paired
    paired: np.ndarray  # (n,) bool: every camera's frame within half a frame of the primary's
    xyz: np.ndarray  # (n, 3) mm (NaN where no label)
    quat: np.ndarray  # (n, 4) qx, qy, qz, qw (NaN where no label)
    servo: np.ndarray | None  # (n,) degrees, None when the dataset has no servo log
    frame_index: np.ndarray  # (n,) the primary camera's frame numbers
    condition: str = ""
    label_reason: np.ndarray | None = None  # (n,) why prepare gave the primary frame no label ('' labelled)


@dataclass
class SequenceData:
    path: Path
    info: dict[str, Any]
    cameras: tuple[str, ...]
    takes: dict[str, Take]
    luma: np.ndarray  # memory-mapped uint8 (M, h, w)

    @property
    def luma_size(self) -> tuple[int, int]:
        return int(self.luma.shape[2]), int(self.luma.shape[1])

    @property
    def luma_resize(self) -> str:
        """How prepare reduced the frames to the luma cache (a name of preprocess.LUMA_NAMES)."""
        return str(self.info.get("luma_size", {}).get("resize", LEGACY_LUMA_NAME))

    @property
    def has_servo(self) -> bool:
        return all(tk.servo is not None and np.isfinite(tk.servo).any() for tk in self.takes.values())

    @property
    def fingerprint(self) -> str | None:
        return self.info.get("fingerprint")

    @property
    def trajectories(self) -> list[str]:
        order = [t for t in self.info.get("trajectories", []) if t in self.takes]
        return order + sorted(t for t in self.takes if t not in order)


def _pair(t_primary: np.ndarray, t_other: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest ``t_other`` for each primary time, and whether it is within tolerance."""
    j = np.clip(np.searchsorted(t_other, t_primary), 1, len(t_other) - 1)
    left_closer = np.abs(t_primary - t_other[j - 1]) <= np.abs(t_other[j] - t_primary)
    j = np.where(left_closer, j - 1, j)
    return j, np.abs(t_other[j] - t_primary) <= tolerance


def open_sequences(path: str | Path, cameras: tuple[str, ...] | list[str] = ("cam0", "cam1")) -> SequenceData:
    """Open a dataset folder as takes of paired frames; ``cameras[0]`` is the primary camera."""
    path = Path(path)
    info_path = path / "meta" / "info.json"
    info = read_json(info_path, missing="not a tipsense dataset folder (run `tipsense prepare` first)")
    if info.get("schema") != DATASET_SCHEMA:
        raise InputError(info_path, f"schema is {info.get('schema')!r}, expected {DATASET_SCHEMA!r}")
    luma = open_luma_cache(path)
    pq = path / "frames.parquet"
    try:
        frames = pd.read_parquet(pq)
    except Exception as e:  # pyarrow raises several types for a broken file
        raise InputError(pq, f"cannot read parquet: {e}") from None
    have = sorted(frames["camera"].unique())
    missing = [c for c in cameras if c not in have]
    if missing:
        raise InputError(pq, f"no frames of camera {missing[0]!r}; the dataset has {', '.join(have) or 'none'}"
                             + ("; train a single-camera model with --cameras cam0" if len(cameras) > 1 else ""))
    fps = float(info.get("fps") or 30.0)
    tolerance = 0.5 / fps
    has_servo = "servo_deg" in frames
    takes = {}
    for tid, g in frames.groupby("trajectory", sort=True):
        by_cam = {c: g[g["camera"] == c].sort_values("frame_index") for c in cameras}
        prim = by_cam[cameras[0]]
        if len(prim) == 0:
            continue
        t = prim["t"].to_numpy(np.float64)
        idx = [prim["cache_index"].to_numpy(np.int64)]
        ok = prim["valid"].to_numpy(bool).copy()
        all_paired = np.ones(len(prim), bool)
        for c in cameras[1:]:
            other = by_cam[c]
            if len(other) < 2:
                ok[:] = all_paired[:] = False
                idx.append(idx[0])
                continue
            j, paired = _pair(t, other["t"].to_numpy(np.float64), tolerance)
            idx.append(other["cache_index"].to_numpy(np.int64)[j])
            all_paired &= paired
            ok &= paired & other["valid"].to_numpy(bool)[j]
        xyz = prim[["x", "y", "z"]].to_numpy(np.float32)
        quat = prim[list(QUAT)].to_numpy(np.float32) if all(q in prim for q in QUAT) else np.full((len(prim), 4), np.nan, np.float32)
        ok &= np.isfinite(xyz).all(1)
        servo = prim["servo_deg"].to_numpy(np.float32) if has_servo else None
        cond = str(prim["condition"].iloc[0]) if "condition" in prim and pd.notna(prim["condition"].iloc[0]) else ""
        label_reason = prim["invalid_reason"].fillna("").to_numpy(str) if "invalid_reason" in prim else None
        takes[str(tid)] = Take(id=str(tid), t=t, luma_index=np.stack(idx, 1), cache_index=idx[0], ok=ok, paired=all_paired, xyz=xyz,
                               quat=quat, servo=servo, frame_index=prim["frame_index"].to_numpy(np.int64), condition=cond,
                               label_reason=label_reason)
    if not takes:
        raise InputError(pq, f"camera {cameras[0]!r} has no frames")
    return SequenceData(path=path, info=info, cameras=tuple(cameras), takes=takes, luma=luma)


def part_mask(take: Take, split: dict[str, Any], part: str) -> np.ndarray:
    """Which frames of ``take`` belong to one part (train / val / test) of a split.json."""
    members = split[part]
    if split["kind"] == "frame":
        return np.isin(take.cache_index, np.asarray(members, np.int64))
    return np.full(len(take.t), take.id in set(map(str, members)))


def open_luma_cache(path: str | Path) -> np.ndarray:
    """The dataset folder's luma cache, memory-mapped (N, h, w) uint8; an error naming the file
    where the dataset has none."""
    luma_path = Path(path) / "cache" / "luma.npy"
    if not luma_path.is_file():
        raise InputError(luma_path, "missing: this dataset has no luma cache (it was prepared by an older "
                                    "tipsense); run `tipsense prepare` again to train TipNet on it")
    return np.load(luma_path, mmap_mode="r")


def read_luma(seq: SequenceData, luma_index: np.ndarray) -> np.ndarray:
    """uint8 (..., h, w) frames for an index array of any shape (one sorted memmap read)."""
    return read_luma_rows(seq.luma, luma_index)


def read_luma_rows(luma: np.ndarray, luma_index: np.ndarray) -> np.ndarray:
    """``read_luma`` on a luma cache itself (open_luma_cache)."""
    flat = luma_index.reshape(-1)
    order = np.argsort(flat, kind="stable")
    out = np.empty((len(flat), *luma.shape[1:]), np.uint8)
    out[order] = luma[flat[order]]
    return out.reshape(*luma_index.shape, *luma.shape[1:])


def windows(takes: list[Take], masks: list[np.ndarray], length: int, burn_in: int = 0, *,
            rng: np.random.Generator) -> list[tuple[int, int]]:
    """Random (take number, start) windows whose scored part (after ``burn_in``) covers the masked
    frames about once per epoch."""
    out = []
    for k, (tk, m) in enumerate(zip(takes, masks)):
        n = len(tk.t)
        usable = int((m & tk.ok).sum())
        if usable == 0 or n < 2:
            continue
        count = max(1, round(usable / max(1, length - burn_in)))
        starts = rng.integers(0, max(1, n - length + 1), size=count)
        out += [(k, int(s)) for s in starts]
    rng.shuffle(out)
    return out
