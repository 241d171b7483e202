"""H.264-in-MP4 writer whose frame timestamps are host-clock seconds, with deterministic bytes.

Every frame's pts (in ``time_base`` units) is its exposure start on the host clock, exactly what a
rig writes; the same frames and times always give the same file (one encoder thread, bit-exact
muxing, no wall-clock creation time).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from ..errors import TipsenseError


class VideoWriter:
    """Write RGB uint8 frames with explicit timestamps: ``with VideoWriter(p, w, h, 30) as vw: vw.write(img, t)``."""

    def __init__(
        self,
        path: str | Path,
        width: int,
        height: int,
        fps: float,
        time_base: Fraction = Fraction(1, 90000),
        *,
        crf: int = 20,
        preset: str = "ultrafast",
    ):
        if width % 2 or height % 2:
            raise TipsenseError(f"H.264 (yuv420p) needs an even frame size, got {width}x{height}")
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self.time_base = Fraction(time_base)
        # bitexact keeps the encoder/library version strings and any clock out of the container.
        self._container = av.open(str(self.path), mode="w", format="mp4", options={"fflags": "+bitexact", "movie_timescale": str(self.time_base.denominator)})
        stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = self.width, self.height
        stream.pix_fmt = "yuv420p"
        stream.time_base = self.time_base
        stream.codec_context.time_base = self.time_base
        stream.thread_count = 1
        stream.codec_context.thread_type = "NONE"
        stream.options = {"crf": str(crf), "preset": preset, "threads": "1"}
        self._stream = stream
        self._last_pts: int | None = None
        self.frames = 0

    def write(self, rgb: np.ndarray, t_s: float) -> None:
        """Encode one HxWx3 uint8 RGB frame whose exposure started at host time ``t_s`` (s)."""
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise TipsenseError(
                f"{self.path}: frame {self.frames}: expected {self.height}x{self.width}x3 uint8, got {rgb.shape} {rgb.dtype}"
            )
        pts = int(round(float(t_s) / self.time_base))
        if self._last_pts is not None and pts <= self._last_pts:
            raise TipsenseError(f"{self.path}: frame {self.frames}: timestamp {t_s} s does not increase")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = pts
        frame.time_base = self.time_base
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self._last_pts = pts
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        for packet in self._stream.encode(None):
            self._container.mux(packet)
        self._container.close()
        self._container = None

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
