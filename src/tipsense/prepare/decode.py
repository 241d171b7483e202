"""One camera stream decoded once: every frame reduced into the dataset's image cache (RGB at
training size and TipNet's luma), keeping what sync needs (light levels, thumbnails, times)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io.video import open_video
from .motion_sync import grey_small
from .reduce import luma_small, resize_frame


@dataclass
class Stream:
    camera: str
    t: np.ndarray
    levels: np.ndarray  # mean grey level per frame
    thumbs: np.ndarray  # (N, h, w) float32 grey, every k-th real pixel (no averaging)
    small: np.ndarray  # (N, h, w) float32 grey, k x k blocks averaged (the motion sync's: no sensor noise)
    cache_start: int
    width: int
    height: int
    fps: float
    exposure_s: float
    readout_s: float = 0.0  # rolling shutter, first row to last (session.json; 0: all rows at once)


def decode_stream(src, images, luma, start: int, expected: int, size, progress_cb, threads, reader=None) -> Stream:
    """Decode one camera once: the colour cache at ``size`` (the seed's networks), the luma cache
    ``luma`` (TipNet's input), and what sync needs (timestamps, mean levels, thumbnails).
    ``reader``: an opened camera reader (a rosbag's camera) instead of ``src``'s video file."""
    v = reader if reader is not None else open_video(src.video, src.pts, threads=threads)
    w, h = v.width, v.height
    stride = max(1, w // 64)
    times = np.empty(expected)
    levels = np.empty(expected)
    thumbs = small = None
    n = 0
    lsize = (luma.shape[2], luma.shape[1])
    for i, t, frame in v.frames(fmt=None):
        rgb = frame.to_ndarray(format="rgb24")
        if i >= expected:
            raise InputError(src.video, f"video holds more frames than its header says ({expected})", frame=i)
        if rgb.shape[:2] != (h, w):
            raise InputError(src.video, f"frame size changes to {rgb.shape[1]}x{rgb.shape[0]}", frame=i)
        images[start + i] = resize_frame(rgb, size)
        try:
            luma[start + i] = luma_small(frame, lsize)
        except InputError as e:  # another camera's size that does not reduce to the dataset's luma size
            raise InputError(src.video, e.message, frame=i) from None
        g = rgb[::stride, ::stride].mean(axis=2, dtype=np.float32)
        block = grey_small(rgb, stride)
        if thumbs is None:
            thumbs = np.empty((expected, *g.shape), dtype=np.float32)
            small = np.empty((expected, *block.shape), dtype=np.float32)
        thumbs[i] = g
        small[i] = block
        levels[i] = g.mean()
        times[i] = t
        n += 1
        progress_cb(1)
    if n != expected:
        raise InputError(src.video, f"video ends early: {n} of {expected} frames decoded (truncated?)", frame=n)
    dt = np.diff(times)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise InputError(src.video, f"frame timestamps do not increase ({times[k - 1]:.6f} then {times[k]:.6f} s)", frame=k)
    period = float(np.median(dt)) if dt.size else 1.0 / 30
    exposure = float(src.exposure_s) if src.exposure_s else period
    return Stream(camera="", t=times, levels=levels, thumbs=thumbs, small=small, cache_start=start, width=w, height=h, fps=1.0 / period, exposure_s=exposure,
                  readout_s=float(src.readout_s))
