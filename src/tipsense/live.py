"""The live pose stream: frames from a video file, a V4L2 camera or a GStreamer pipeline go through
a TipEstimator, and one record per frame goes to stdout (JSON lines), a CSV / JSON-lines file, UDP
datagrams or a ROS 2 topic.

Real time means never falling behind: a capture thread reads the source at its own rate into a
one-slot buffer and the estimator always takes the newest frame; a frame overwritten before it was
estimated is dropped and counted. ``fast=True`` (files only) instead hands over every frame as
fast as the estimator takes them. A live camera that disconnects is reopened; the end of a file
ends the run; Ctrl-C or SIGTERM ends it between two frames, flushes the outputs and returns
normally.
"""

from __future__ import annotations

import contextlib
import json
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, TipsenseError
from .fsutil import atomic_file
from .io.video import RAW_SUFFIXES, read_pts_file

FIELDS = ("t", "frame", "x", "y", "z", "latency_ms")


@dataclass
class Frame:
    index: int  # 0-based position in the source stream
    t: float  # capture time, s: the file's pts (host clock of the recording) or arrival time (live)
    image: np.ndarray | None  # None marks a frame the decoder could not read
    captured: float  # time.perf_counter() when the capture thread got it, for latency


# ---------------------------------------------------------------- sources


class _AvSource:
    """A video file or a V4L2 device, decoded by PyAV."""

    def __init__(self, spec: str, *, fmt: str | None = None, live: bool = False, options: dict | None = None,
                 times: np.ndarray | None = None):
        self.spec, self.fmt, self.live, self.options = spec, fmt, live, options or {}
        self.times = times  # capture times from a pts file, for raw H.264 that carries none
        self.container = None
        self.fps: float | None = None

    def open(self) -> None:
        import av

        try:
            self.container = av.open(self.spec, format=self.fmt, options=self.options)
            stream = self.container.streams.video[0]
        except (av.FFmpegError, OSError, IndexError) as e:
            self.close()
            raise InputError(self.spec, f"cannot open as a video source: {e}") from None
        self.stream = stream
        self.fps = float(stream.average_rate) if stream.average_rate else None

    def frames(self) -> Iterator[Frame]:
        import av

        index = 0
        for packet in self.container.demux(self.stream):
            try:
                decoded = packet.decode()
            except av.FFmpegError:
                # A damaged packet: skip it, the stream goes on at the next one.
                yield Frame(index, float("nan"), None, time.perf_counter())
                index += 1
                continue
            for f in decoded:
                if self.times is not None:
                    t = float(self.times[index]) if index < len(self.times) else float("nan")
                elif self.live or f.time is None:
                    t = time.time()
                else:
                    t = float(f.time)
                yield Frame(index, t, f.to_ndarray(format="rgb24"), time.perf_counter())
                index += 1

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = None


_CAPS_W = re.compile(r"width=(?:\(int\))?(\d+)")
_CAPS_H = re.compile(r"height=(?:\(int\))?(\d+)")


class GstSource:
    """A GStreamer pipeline run by ``gst-launch-1.0`` as a subprocess, raw RGB frames read from its
    stdout. The pipeline's caps must state width and height (e.g. Jetson:
    ``nvarguscamerasrc ! video/x-raw(memory:NVMM),width=480,height=360,framerate=30/1 ! nvvidconv``).
    ``! videoconvert ! video/x-raw,format=RGB ! fdsink fd=1`` is appended unless it ends in a sink."""

    live = True

    def __init__(self, pipeline: str):
        self.pipeline = pipeline.strip()
        widths, heights = _CAPS_W.findall(self.pipeline), _CAPS_H.findall(self.pipeline)
        if not widths or not heights:
            raise TipsenseError(
                f"GStreamer pipeline {self.pipeline!r}: state the frame size in its caps "
                "(…,width=480,height=360,…) so raw frames can be read"
            )
        self.width, self.height = int(widths[-1]), int(heights[-1])
        if not re.search(r"\bfdsink\b", self.pipeline):
            self.pipeline += f" ! videoconvert ! video/x-raw,format=RGB,width={self.width},height={self.height} ! fdsink fd=1"
        self.proc: subprocess.Popen | None = None
        self.fps = None

    def open(self) -> None:
        exe = shutil.which("gst-launch-1.0")
        if exe is None:
            raise TipsenseError(
                "gst-launch-1.0 not found: install GStreamer (apt install gstreamer1.0-tools "
                "gstreamer1.0-plugins-base) to read a pipeline source"
            )
        self.proc = subprocess.Popen(
            [exe, "-q", *shlex.split(self.pipeline)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, bufsize=0
        )

    def frames(self) -> Iterator[Frame]:
        n = self.width * self.height * 3
        index = 0
        while True:
            buf = bytearray(n)
            view, got = memoryview(buf), 0
            while got < n:
                k = self.proc.stdout.readinto(view[got:])
                if not k:
                    break
                got += k
            if got == 0:
                return
            if got < n:  # the pipeline died mid-frame
                yield Frame(index, float("nan"), None, time.perf_counter())
                return
            image = np.frombuffer(buf, dtype=np.uint8).reshape(self.height, self.width, 3)
            yield Frame(index, time.time(), image, time.perf_counter())
            index += 1

    def close(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc = None


def open_source(spec: str, *, size: tuple[int, int] | None = None, fps: float | None = None):
    """A source for ``spec``: a GStreamer pipeline (contains ``!``), a V4L2 device (``/dev/videoN``),
    or a video file. Opens it once, so an unreadable source fails here with a clear error."""
    if "!" in spec:
        source = GstSource(spec)
    elif spec.startswith("/dev/video") or spec.startswith("v4l2:"):
        device = spec.removeprefix("v4l2:")
        options = {}
        if size:
            options["video_size"] = f"{size[0]}x{size[1]}"
        if fps:
            options["framerate"] = str(fps)
        source = _AvSource(device, fmt="v4l2", live=True, options=options)
    else:
        path = Path(spec)
        if not path.is_file():
            raise InputError(path, "no such video file (a source is a file, /dev/videoN or a GStreamer pipeline)")
        times = None
        pts = path.with_suffix(".pts")
        if path.suffix.lower() in RAW_SUFFIXES and pts.is_file():
            # An rpicam-vid / picamera2 recording: the capture times live in its --save-pts file.
            times = read_pts_file(pts)
        source = _AvSource(str(path), times=times)
    source.open()
    return source


# ---------------------------------------------------------------- the one-slot buffer


class LatestSlot:
    """Holds at most one frame. ``drop=True``: a new frame replaces an unread one (counted in
    ``dropped``); ``drop=False``: the producer waits until the frame was taken."""

    def __init__(self, *, drop: bool):
        self.drop = drop
        self.dropped = 0
        self._item: Frame | None = None
        self._closed = False
        self._cond = threading.Condition()

    def put(self, item: Frame) -> None:
        with self._cond:
            if self.drop:
                if self._item is not None:
                    self.dropped += 1
            else:
                while self._item is not None and not self._closed:
                    self._cond.wait()
            self._item = item
            self._cond.notify_all()

    def get(self, timeout: float = 0.2) -> Frame | None:
        """The newest frame; None when closed and empty. Waits in short steps so Ctrl-C gets through."""
        with self._cond:
            while self._item is None:
                if self._closed:
                    return None
                self._cond.wait(timeout)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


# ---------------------------------------------------------------- sinks


class _StdoutSink:
    def __init__(self, stream=None):
        self.stream = stream or sys.stdout

    def write(self, rec: dict) -> None:
        self.stream.write(json.dumps(rec) + "\n")
        self.stream.flush()  # a controller reading the pipe wants each pose now

    def close(self, ok: bool = True) -> None:
        self.stream.flush()


class _FileSink:
    """CSV (``.csv``) or JSON lines (anything else), written to a temporary sibling and renamed into
    place when the run ends (also on Ctrl-C), so a failed run leaves no half file."""

    def __init__(self, path: Path):
        self.path = path
        self.csv = path.suffix.lower() == ".csv"
        self._cm = atomic_file(path)
        self._tmp = self._cm.__enter__()
        self._f = open(self._tmp, "w", encoding="utf-8", newline="")
        if self.csv:
            self._f.write(",".join(FIELDS) + "\n")

    def write(self, rec: dict) -> None:
        if self.csv:
            self._f.write(",".join(repr(rec[k]) if isinstance(rec[k], float) else str(rec[k]) for k in FIELDS) + "\n")
        else:
            self._f.write(json.dumps(rec) + "\n")

    def close(self, ok: bool = True) -> None:
        self._f.close()
        if ok:
            self._cm.__exit__(None, None, None)
        else:
            try:
                self._cm.__exit__(TipsenseError, TipsenseError("run failed"), None)
            except TipsenseError:
                pass


def parse_udp(url: str) -> tuple[str, int]:
    m = re.fullmatch(r"udp://(\[[^\]]+\]|[^:/]+):(\d+)", url)
    if not m:
        raise TipsenseError(f"{url!r}: a UDP output is udp://HOST:PORT")
    host, port = m.group(1).strip("[]"), int(m.group(2))
    if not 0 < port < 65536:
        raise TipsenseError(f"{url!r}: port must be 1..65535")
    return host, port


# Anything that starts like a URL ("udp:/h:p", "udp//h:p", "UDP://", "tcp://") was meant as an
# address, not as the name of a file to create in the current folder.
_URL_LIKE = re.compile(r"^\s*(udp[:/\\]|[a-z][a-z0-9+.-]*://)", re.IGNORECASE)


def check_not_url_typo(out: str) -> None:
    """TipsenseError for an --out that looks like a mistyped address rather than a file name."""
    if out.startswith("udp://") or not _URL_LIKE.match(out):
        return
    raise TipsenseError(f"--out {out!r}: not a file name and not a UDP address; a UDP output is "
                        f"written udp://HOST:PORT (lower-case, two slashes)")


class _UdpSink:
    """One JSON datagram per frame to the one address the user named; nothing is bound or listened on
    beyond the ephemeral port the OS picks for sending."""

    def __init__(self, url: str):
        host, port = parse_udp(url)
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except socket.gaierror as e:
            raise TipsenseError(f"{url}: cannot resolve host {host!r}: {e.strerror}") from None
        except UnicodeError:  # Python's IDNA codec refuses an empty or over-long label
            raise TipsenseError(f"{url}: {host!r} is not a valid host name") from None
        family, kind, proto, _, addr = infos[0]
        self.url = url
        self.sock = socket.socket(family, kind, proto)
        try:
            self.sock.connect(addr)
        except OSError as e:
            self.sock.close()
            raise self._error(e) from None

    def _error(self, e: OSError) -> TipsenseError:
        hint = " (a broadcast address needs SO_BROADCAST; name one host)" if isinstance(e, PermissionError) else ""
        return TipsenseError(f"{self.url}: cannot send there: {e.strerror or e}{hint}")

    def write(self, rec: dict) -> None:
        try:
            self.sock.send(json.dumps(rec).encode())
        except PermissionError as e:  # a firewall or policy: every later datagram would fail too
            raise self._error(e) from None
        except OSError:
            pass  # nobody listening (ICMP refused) or a passing network hiccup must not stop the robot's loop

    def close(self, ok: bool = True) -> None:
        self.sock.close()


class _Ros2Sink:
    """geometry_msgs/PointStamped on ``topic``, in metres, stamped with the frame's capture time."""

    def __init__(self, topic: str, frame_id: str = "base"):
        try:
            import rclpy
            from geometry_msgs.msg import PointStamped
        except ImportError:
            raise TipsenseError("--ros2 needs ROS 2 (rclpy and geometry_msgs importable; source your ROS setup)") from None
        self.rclpy, self.msg_type, self.frame_id = rclpy, PointStamped, frame_id
        if not rclpy.ok():
            rclpy.init()
        self.node = rclpy.create_node("tipsense_live")
        self.pub = self.node.create_publisher(PointStamped, topic, 10)

    def write(self, rec: dict) -> None:
        msg = self.msg_type()
        sec = int(rec["t"])
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, int((rec["t"] - sec) * 1e9)
        msg.header.frame_id = self.frame_id
        msg.point.x, msg.point.y, msg.point.z = rec["x"] / 1000.0, rec["y"] / 1000.0, rec["z"] / 1000.0
        self.pub.publish(msg)

    def close(self, ok: bool = True) -> None:
        self.node.destroy_node()


def make_sink(out: str):
    if out == "-":
        return _StdoutSink()
    check_not_url_typo(out)
    if out.startswith("udp://"):
        return _UdpSink(out)
    return _FileSink(Path(out))


# ---------------------------------------------------------------- the loop


def _capture(source, slot: LatestSlot, stop: threading.Event, state: dict, *, fast: bool, reopen_s: float) -> None:
    """Capture thread: read frames into ``slot``; pace files at their own rate unless ``fast``.

    A live source that stops delivering (stream ended, device unplugged, pipeline died) is
    reopened every half second; the run gives up when no frame has come for ``reopen_s``.
    """
    import av

    start_wall = start_t = None
    lost_since = None
    try:
        while not stop.is_set():
            try:
                for fr in source.frames():
                    if stop.is_set():
                        return
                    if fr.image is None:
                        state["corrupt"] += 1
                        continue
                    state["captured"] += 1
                    lost_since = None
                    if not source.live and not fast:
                        if start_wall is None:
                            start_wall, start_t = time.perf_counter(), fr.t
                        delay = start_wall + (fr.t - start_t) - time.perf_counter()
                        if delay > 0:
                            stop.wait(delay)
                        fr.captured = time.perf_counter()
                    slot.put(fr)
            except (OSError, av.FFmpegError):
                if not source.live:
                    raise
                # An unplugged V4L2 device raises instead of ending its stream: same as lost.
            if not source.live:
                return  # end of file: the run ends cleanly
            source.close()
            lost_since = lost_since or time.monotonic()
            last_error = "it stopped delivering frames"
            while not stop.is_set():
                # Wait before every attempt: a pipeline that opens but dies at once must not spin.
                stop.wait(0.5)
                if time.monotonic() - lost_since > reopen_s:
                    state["error"] = TipsenseError(f"camera lost and not back within {reopen_s:g} s: {last_error}")
                    return
                try:
                    source.open()
                    state["reopened"] += 1
                    break
                except TipsenseError as e:
                    last_error = str(e)
    except Exception as e:  # surfaced by the main thread; a dead capture thread must not hang the run
        state["error"] = e
    finally:
        slot.close()


@contextlib.contextmanager
def _stop_between_frames(stop: threading.Event, requested: dict):
    """Ctrl-C or SIGTERM during the block ends the stream between two frames: the handler only
    sets ``stop`` (the capture thread then ends and closes the slot), so every output holds the
    same complete records. A KeyboardInterrupt could land between two sinks' writes. A second
    signal gets the previous handler (KeyboardInterrupt, or the CLI's SIGTERM unwinding) at once,
    for a source that hangs."""
    if threading.current_thread() is not threading.main_thread():
        yield  # handlers can only be set from the main thread; Ctrl-C stays a KeyboardInterrupt
        return
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, handler in old.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)

    def on_signal(signum, frame) -> None:
        requested["signal"] = signum
        stop.set()
        restore()

    for sig in old:
        signal.signal(sig, on_signal)
    try:
        yield
    finally:
        restore()


def run_live(
    model,
    source,
    *,
    out: str | list[str] = "-",
    fast: bool = False,
    backend: str | None = None,
    threads: int | None = None,
    postprocess=(),
    ros2: str | None = None,
    reopen_s: float = 10.0,
    max_frames: int | None = None,
    size: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """Stream tip positions for ``source`` (a spec for :func:`open_source`, or an opened source
    object) through ``model`` (a model folder, an .onnx file or a loaded TipEstimator) to every
    output in ``out``. Returns run statistics: frames (estimated),
    dropped (overwritten before estimation), corrupt (unreadable frames skipped), reopened,
    interrupted (Ctrl-C), seconds, fps."""
    from .estimator import TipEstimator

    outs = [out] if isinstance(out, str) else list(out)
    owns_estimator = not isinstance(model, TipEstimator)
    est = TipEstimator.load(model, backend=backend, threads=threads, postprocess=postprocess) if owns_estimator else model
    sinks: list = []
    src = None
    try:
        for o in outs:  # validate every output before any frame is read
            sinks.append(make_sink(o))
        if ros2:
            sinks.append(_Ros2Sink(ros2))
        if isinstance(source, str):
            src = open_source(source, size=size)
        else:  # an already opened source object (open/frames/close/live), e.g. a custom camera
            src, source = source, getattr(source, "spec", type(source).__name__)
    except BaseException:
        for s in sinks:
            s.close(ok=False)
        if owns_estimator:
            est.close()
        raise

    backend_name = est.backend
    slot = LatestSlot(drop=not (fast and not src.live))
    stop = threading.Event()
    state = {"captured": 0, "corrupt": 0, "reopened": 0, "error": None}
    thread = threading.Thread(
        target=_capture, args=(src, slot, stop, state), kwargs={"fast": fast, "reopen_s": reopen_s}, daemon=True
    )
    frames, bad_frames, interrupted, ok = 0, 0, False, False
    requested: dict = {}
    t_start = time.perf_counter()
    thread.start()
    try:
        with _stop_between_frames(stop, requested):
            while max_frames is None or frames < max_frames:
                fr = slot.get()
                if fr is None or requested:
                    break
                try:
                    e = est.estimate(fr.image, fr.t)
                except InputError:
                    bad_frames += 1  # a frame of the wrong shape from a misbehaving source
                    continue
                rec = {
                    "t": fr.t,
                    "frame": fr.index,
                    "x": e.x,
                    "y": e.y,
                    "z": e.z,
                    "latency_ms": (time.perf_counter() - fr.captured) * 1e3,
                }
                for s in sinks:
                    s.write(rec)
                frames += 1
        interrupted = bool(requested)
        ok = interrupted or state["error"] is None
    except KeyboardInterrupt:
        interrupted, ok = True, True
    finally:
        stop.set()
        slot.close()
        thread.join(timeout=2.0)
        for s in sinks:
            s.close(ok=ok)
        src.close()
        if owns_estimator:
            est.close()
    if state["error"] is not None and not interrupted:
        err = state["error"]
        raise err if isinstance(err, TipsenseError) else TipsenseError(f"{source}: capture failed: {err}")
    seconds = time.perf_counter() - t_start
    return {
        "source": source,
        "frames": frames,
        "captured": state["captured"],
        "dropped": slot.dropped,
        "corrupt": state["corrupt"] + bad_frames,
        "reopened": state["reopened"],
        "interrupted": interrupted,
        "seconds": round(seconds, 3),
        "fps": round(frames / seconds, 2) if seconds > 0 else None,
        "backend": backend_name,
    }
