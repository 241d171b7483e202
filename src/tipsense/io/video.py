"""Read camera videos with PyAV: MP4/MKV (timestamps from each frame's pts) or raw H.264 with the
`# timecode format v2` pts file that rpicam-vid --save-pts and picamera2 write (ms per line).

Iterating a reader yields ``(frame_index, t_host_s, rgb)`` with rgb a HxWx3 uint8 array.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..errors import InputError

RAW_SUFFIXES = {".h264", ".264", ".avc"}
_DECIMAL = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?", re.ASCII)  # a pts line: ms


def read_pts_file(path: str | Path) -> np.ndarray:
    """Timestamps (s) from a `# timecode format v2` file: one time in milliseconds per line."""
    from .text import decode_text

    path = Path(path)
    try:
        text = decode_text(path.read_bytes())  # any editor's re-save reads; bad bytes fail below
    except OSError as e:
        raise InputError(path, f"cannot read pts file: {e.strerror or e}") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip().lower().startswith("# timecode format v2"):
        raise InputError(path, "not a timecode file: the first line must be '# timecode format v2'", line=1)
    out = []
    for n, line in enumerate(lines[1:], start=2):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if not _DECIMAL.fullmatch(s):  # float() would also take "1_000", "infinity", "١٢"
            raise InputError(path, f"not a timestamp in ms: {s!r}", line=n)
        v = float(s)
        if not np.isfinite(v):
            raise InputError(path, f"not a finite timestamp: {s!r}", line=n)
        if out and v <= out[-1][0]:
            raise InputError(path, f"timestamps must increase ({out[-1][0]} then {v} ms)", line=n)
        out.append((v, n))
    if not out:
        raise InputError(path, "pts file holds no timestamps", line=1)
    return np.array([v for v, _ in out], dtype=np.float64) / 1000.0


class VideoReader:
    """An open camera video. Use as an iterator (and a context manager to close it early)."""

    def __init__(self, path: str | Path, pts: str | Path | None = None, *, threads: int | None = None):
        import av

        self.path = Path(path)
        self.pts_path = None if pts is None else Path(pts)
        if not self.path.is_file():
            raise InputError(self.path, "video file not found")
        self.raw = self.path.suffix.lower() in RAW_SUFFIXES
        if self.raw and self.pts_path is None:
            beside = self.path.with_suffix(".pts")
            if beside.is_file():
                self.pts_path = beside
        self._pts = read_pts_file(self.pts_path) if self.pts_path is not None else None
        self._threads = threads
        if self.path.stat().st_size == 0:
            raise InputError(self.path, "not a readable video: the file is empty (0 bytes)")
        try:
            self._container = av.open(str(self.path), format="h264" if self.raw else None)
        except (av.error.FFmpegError, OSError) as e:
            # An MP4 cut short (a recording that was interrupted, a partial copy) loses its index,
            # which the muxer writes last: FFmpeg's "invalid data" then means truncated.
            reason = getattr(e, "strerror", None) or str(e)
            raise InputError(self.path, f"not a readable video ({reason}): truncated, damaged or not a video") from None
        if not self._container.streams.video:
            self._container.close()
            raise InputError(self.path, "holds no video stream")
        stream = self._container.streams.video[0]
        self._stream = stream
        cc = stream.codec_context
        if cc is None:
            self._container.close()
            raise InputError(self.path, "not a readable video: no decodable video stream (truncated or damaged?)")
        self.codec = cc.name
        self.width = int(cc.width or 0)
        self.height = int(cc.height or 0)
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        self.fps = float(rate) if rate else None
        self.time_base = stream.time_base
        if self._pts is not None:
            self.frame_count = len(self._pts)
            if len(self._pts) > 1:
                self.fps = float((len(self._pts) - 1) / (self._pts[-1] - self._pts[0]))
        else:
            self.frame_count = int(stream.frames) or None
        if stream.duration is not None and stream.time_base is not None:
            self.duration_s = float(stream.duration * stream.time_base)
        elif self._pts is not None and len(self._pts) > 1:
            self.duration_s = float(self._pts[-1] - self._pts[0] + 1.0 / self.fps)
        elif self._container.duration:
            self.duration_s = self._container.duration / 1_000_000
        else:
            self.duration_s = None
        if self.raw and self._pts is None:
            self.close()
            raise InputError(self.path, f"raw H.264 has no timestamps: give its pts file (looked for {self.path.with_suffix('.pts').name})")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        c = getattr(self, "_container", None)
        if c is not None:
            c.close()
            self._container = None

    def __len__(self) -> int:
        if self.frame_count is None:
            raise TypeError("frame count unknown for this video")
        return self.frame_count

    def frames(self, fmt: str = "rgb24") -> Iterator[tuple[int, float, np.ndarray]]:
        """Decode in order; ``fmt`` is any PyAV pixel format (rgb24 gives HxWx3 uint8), or None for
        the decoder's own ``av.VideoFrame`` (what TipNet's luma path reads without converting)."""
        import av

        if self._container is None:
            raise InputError(self.path, "video reader is closed")
        stream = self._stream
        if self._threads is not None:
            stream.codec_context.thread_count = int(self._threads)
            stream.thread_type = "SLICE" if self._threads == 1 else "AUTO"
        else:
            stream.thread_type = "AUTO"
        tb = stream.time_base or Fraction(1, 1)
        i = 0
        try:
            for frame in self._container.decode(stream):
                if self._pts is not None:
                    if i >= len(self._pts):
                        raise InputError(self.path, f"video has more frames than {self.pts_path} has timestamps ({len(self._pts)})", frame=i)
                    t = float(self._pts[i])
                elif frame.pts is not None:
                    t = float(frame.pts * tb)
                elif frame.time is not None:
                    t = float(frame.time)
                else:
                    raise InputError(self.path, "frame has no timestamp", frame=i)
                yield i, t, (frame if fmt is None else frame.to_ndarray(format=fmt))
                i += 1
        except av.error.FFmpegError as e:
            # A file cut short raises here (one decoder thread) or ends early below (the automatic
            # threads on two cores, for one): say how far it got either way.
            of = f" after {i} of {self.frame_count} frames (truncated or damaged?)" if self.frame_count else ""
            raise InputError(self.path, f"decoding failed{of}: {e}", frame=i) from None
        finally:
            self.close()
        if self._pts is not None and i != len(self._pts):
            raise InputError(self.path, f"decoded {i} frames but {self.pts_path} lists {len(self._pts)} timestamps", frame=i)
        if self._pts is None and self.frame_count and i < self.frame_count:
            raise InputError(self.path, f"video ends early: decoding stopped after {i} of {self.frame_count} frames (truncated?)", frame=i)
        if i == 0:
            raise InputError(self.path, "no frame could be decoded", frame=0)

    def __iter__(self):
        return self.frames()

    def timestamps(self) -> np.ndarray:
        """Every frame's time (s) without converting pixels (demux + decode only)."""
        return np.array([t for _, t, _ in self.frames(fmt="gray")], dtype=np.float64)


def open_video(path: str | Path, pts: str | Path | None = None, *, threads: int | None = None) -> VideoReader:
    """Open a camera video (MP4, MKV or raw .h264 + pts file; a ``.pts`` beside a .h264 is found)."""
    return VideoReader(path, pts, threads=threads)


def probe_video(path: str | Path, pts: str | Path | None = None) -> dict:
    """What a video holds, from its container (no decoding): codec, size, frames, fps, duration."""
    with open_video(path, pts) as v:
        return {
            "file": str(v.path),
            "codec": v.codec,
            "width": v.width,
            "height": v.height,
            "frame_count": v.frame_count,
            "fps": v.fps,
            "duration_s": v.duration_s,
            "pts_file": None if v.pts_path is None else str(v.pts_path),
        }
