"""Read a take recorded as a rosbag2 (sqlite3 or MCAP storage) with ``rosbags``, no ROS install: the
cameras (sensor_msgs/CompressedImage JPEG/PNG or sensor_msgs/Image), the tip and base bodies
(geometry_msgs/PoseStamped, as mocap4r2 and vrpn_mocap publish them) and the servo
(sensor_msgs/JointState), all on their header stamps, into the structures prepare reads from MP4s,
Motive CSVs and servo logs: a camera reader like :class:`tipsense.io.video.VideoReader`, a
:class:`tipsense.io.motive.MotiveTake`, and a servo table ``t, goal_deg, present_deg``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError, import_extra
from .motive import MotiveTake

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
JOINT_TYPE = "sensor_msgs/msg/JointState"
ROLES = ("cam0", "cam1", "tip", "base", "servo")
# Raw image encodings (sensor_msgs/image_encodings) -> (channels, PyAV pixel format).
RAW_ENCODINGS = {"rgb8": (3, "rgb24"), "bgr8": (3, "bgr24"), "mono8": (1, "gray"), "rgba8": (4, "rgba"), "bgra8": (4, "bgra")}
QUAT_NORM_TOL = 0.01


def _rosbags():
    """rosbags' reader and ROS 2 type store, or MissingExtra naming [ros]."""
    import_extra("rosbags", "ros", "reading a rosbag2 take")
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    return AnyReader, AnyReaderError, get_typestore(Stores.ROS2_HUMBLE)


def _storage(path: Path) -> str:
    if any(path.glob("*.mcap")):
        return "mcap"
    if any(path.glob("*.db3")):
        return "sqlite3"
    return "unknown"


def _open(path: Path):
    """An open AnyReader on the bag folder; InputError naming the folder when it is not a rosbag2."""
    AnyReader, AnyReaderError, store = _rosbags()
    path = Path(path)
    if not path.is_dir() or not (path / "metadata.yaml").is_file():
        raise InputError(path, "not a rosbag2 folder (it needs a metadata.yaml beside its .db3 or .mcap files)")
    reader = AnyReader([path], default_typestore=store)
    try:
        reader.open()
    except AnyReaderError as e:
        raise InputError(path, f"cannot read the rosbag2: {e}") from None
    return reader


def inspect_bag(path: str | Path) -> dict:
    """What a rosbag2 holds: storage, time span and, per topic, its type, message count, rate and
    time span (the bag's receive clock, s; no message is decoded)."""
    path = Path(path)
    reader = _open(path)
    try:
        per: dict[str, list[int]] = {}
        types: dict[str, str] = {}
        for conn in reader.connections:
            types[conn.topic] = conn.msgtype
            per.setdefault(conn.topic, [])
        for conn, ns, _ in reader.messages():
            per[conn.topic].append(ns)
        topics = {}
        for topic, stamps in sorted(per.items()):
            s = np.array(stamps, dtype=np.int64) * 1e-9
            span = float(s[-1] - s[0]) if s.size > 1 else 0.0
            topics[topic] = {"type": types[topic], "count": int(s.size),
                             "rate_hz": (s.size - 1) / span if span > 0 else None,
                             "start_s": float(s[0]) if s.size else None, "end_s": float(s[-1]) if s.size else None}
        return {"path": str(path), "storage": _storage(path), "messages": int(sum(len(v) for v in per.values())),
                "start_s": reader.start_time * 1e-9 if per else None, "end_s": reader.end_time * 1e-9 if per else None,
                "duration_s": reader.duration * 1e-9 if per else 0.0, "topics": topics}
    finally:
        reader.close()


def _connections(reader, path: Path, topic: str, allowed: tuple[str, ...], role: str):
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        have = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
        raise InputError(path, f"{role}: no topic {topic!r} in the bag (its topics: {have})")
    bad = [c.msgtype for c in conns if c.msgtype not in allowed]
    if bad:
        raise InputError(path, f"{role}: topic {topic!r} holds {bad[0]}, expected {' or '.join(allowed)}")
    return conns


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _increasing(path: Path, topic: str, t: np.ndarray) -> None:
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = int(back[0]) + 1
        raise InputError(path, f"topic {topic!r}: header stamps do not increase ({t[k - 1]:.6f} then {t[k]:.6f} s)", frame=k)


class BagCamera:
    """One camera topic of a bag, read like :class:`tipsense.io.video.VideoReader`: ``width``,
    ``height``, ``fps``, ``frame_count``, ``timestamps()`` (header stamps, host clock s) and
    ``frames(fmt)`` yielding ``(index, t, frame)``; ``fmt`` a PyAV pixel format ("rgb24": HxWx3 uint8)
    or None for the decoded ``av.VideoFrame``. Frames are decoded on demand, one pass per call."""

    def __init__(self, path: Path, topic: str):
        self.path, self.topic = Path(path), topic
        reader = _open(self.path)
        try:
            conns = _connections(reader, self.path, topic, IMAGE_TYPES, "camera")
            self.msgtype = conns[0].msgtype
            stamps, first = [], None
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stamps.append(_stamp(msg))
                if first is None:
                    first = self._decode(msg, 0)
        finally:
            reader.close()
        if not stamps:
            raise InputError(self.path, f"camera topic {topic!r} holds no message", frame=0)
        self._t = np.array(stamps, dtype=np.float64)
        _increasing(self.path, topic, self._t)
        self.frame_count = int(self._t.size)
        self.height, self.width = first.height, first.width
        self.fps = 1.0 / float(np.median(np.diff(self._t))) if self._t.size > 1 else None
        self.duration_s = float(self._t[-1] - self._t[0]) + (1.0 / self.fps if self.fps else 0.0)
        self.codec = "jpeg/png" if self.msgtype.endswith("CompressedImage") else "raw"
        self.pts_path = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        pass  # each pass opens and closes the bag itself

    def __len__(self) -> int:
        return self.frame_count

    def timestamps(self) -> np.ndarray:
        return self._t.copy()

    def _decode(self, msg, i: int):
        import av

        if self.msgtype.endswith("CompressedImage"):
            fmt = msg.format.lower()
            codec = "png" if "png" in fmt else "mjpeg" if ("jpeg" in fmt or "jpg" in fmt) else None
            if codec is None:
                raise InputError(self.path, f"topic {self.topic!r}: compressed format {msg.format!r} is neither JPEG nor PNG", frame=i)
            try:
                frames = av.CodecContext.create(codec, "r").decode(av.Packet(bytes(msg.data)))
            except av.error.FFmpegError as e:
                raise InputError(self.path, f"topic {self.topic!r}: cannot decode the {codec} image: {e}", frame=i) from None
            if not frames:
                raise InputError(self.path, f"topic {self.topic!r}: the compressed image decodes to nothing", frame=i)
            return frames[0]
        enc = msg.encoding.lower()
        if enc not in RAW_ENCODINGS:
            raise InputError(self.path, f"topic {self.topic!r}: image encoding {msg.encoding!r} not supported "
                                        f"(one of {', '.join(RAW_ENCODINGS)})", frame=i)
        ch, pix = RAW_ENCODINGS[enc]
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8)
        if step < w * ch or data.size < h * step:
            raise InputError(self.path, f"topic {self.topic!r}: {data.size} bytes for a {w}x{h} {enc} image of step {step}", frame=i)
        arr = data[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch) if ch > 1 else data[: h * step].reshape(h, step)[:, :w]
        return av.VideoFrame.from_ndarray(np.ascontiguousarray(arr), format=pix)

    def frames(self, fmt: str | None = "rgb24") -> Iterator[tuple[int, float, object]]:
        reader = _open(self.path)
        try:
            conns = _connections(reader, self.path, self.topic, IMAGE_TYPES, "camera")
            for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                frame = self._decode(reader.deserialize(raw, conn.msgtype), i)
                if (frame.width, frame.height) != (self.width, self.height):
                    raise InputError(self.path, f"topic {self.topic!r}: frame size changes to {frame.width}x{frame.height}", frame=i)
                yield i, float(self._t[i]), (frame if fmt is None else frame.to_ndarray(format=fmt))
        finally:
            reader.close()

    def __iter__(self):
        return self.frames()


@dataclass
class BagTake:
    """A rosbag2 take in prepare's structures: ``cameras`` (name -> BagCamera), ``mocap`` (a
    MotiveTake whose rigid bodies are "tip" and, when given, "base", mm on the mocap's header
    stamps), ``servo`` (t, goal_deg, present_deg; goal NaN: a JointState carries no goal) or None."""

    path: Path
    storage: str
    cameras: dict[str, BagCamera]
    mocap: MotiveTake
    servo: pd.DataFrame | None


def _poses(reader, path: Path, topic: str, role: str) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (n,), rows (n, 7) x, y, z mm, qx, qy, qz, qw) of a PoseStamped topic; a message
    without a usable rotation (a zero or non-finite quaternion: what some drivers send for a lost
    body) becomes an untracked row."""
    conns = _connections(reader, path, topic, (POSE_TYPE,), role)
    t, rows = [], []
    for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        p, q = msg.pose.position, msg.pose.orientation
        row = np.array([p.x * 1000.0, p.y * 1000.0, p.z * 1000.0, q.x, q.y, q.z, q.w], dtype=np.float64)
        norm = float(np.linalg.norm(row[3:]))
        if not np.all(np.isfinite(row)) or norm < 1e-9:
            row[:] = np.nan
        elif abs(norm - 1.0) > QUAT_NORM_TOL:
            raise InputError(path, f"topic {topic!r}: quaternion norm {norm:.4f} is far from 1", frame=i)
        t.append(_stamp(msg))
        rows.append(row)
    if not t:
        raise InputError(path, f"{role}: topic {topic!r} holds no message")
    t = np.array(t)
    _increasing(path, topic, t)
    return t, np.array(rows)


def _mocap_take(path: Path, bodies: dict[str, tuple[np.ndarray, np.ndarray]], topics: dict[str, str]) -> MotiveTake:
    """The bodies on one regular sample grid, as a Motive export holds them: a sample a body has no
    message for is an untracked row (mocap drivers publish nothing for a lost body)."""
    first = next(iter(bodies.values()))[0]
    if first.size < 2:
        raise InputError(path, f"topic {topics['tip']!r}: fewer than two poses")
    # The sample period: first from the median step, then from a line through every stamp against
    # its sample number (stamps written with microseconds make single steps uneven).
    rate = 1.0 / float(np.median(np.diff(first)))
    t0 = min(float(t[0]) for t, _ in bodies.values())
    k = np.concatenate([np.round((t - t0) * rate) for t, _ in bodies.values()])
    stamps_all = np.concatenate([t for t, _ in bodies.values()])
    if np.ptp(k) > 0:
        slope, intercept = np.polyfit(k, stamps_all, 1)
        rate, t0 = 1.0 / float(slope), float(intercept)
    n = int(max(round((float(t[-1]) - t0) * rate) for t, _ in bodies.values())) + 1
    grid = t0 + np.arange(n) / rate
    take = MotiveTake(path=path, meta={
        "format_version": None, "take_name": path.name, "export_rate_hz": rate, "capture_rate_hz": rate,
        "frame_rate_for_t_hz": rate, "length_units": "Meters", "position_units": "mm", "rotation_type": "Quaternion",
        "rotation_type_assumed": False, "capture_start_time": None, "frames": n, "first_frame": 0,
        "duration_s": float(grid[-1] - grid[0]), "has_timecode": False, "source": "rosbag2", "topics": dict(topics),
        "extra": {}})
    for name, (t, rows) in bodies.items():
        slot = np.round((t - t0) * rate).astype(np.int64)
        twice = np.flatnonzero(np.diff(slot) == 0)
        if twice.size:
            k = int(twice[0]) + 1
            raise InputError(path, f"topic {topics[name]!r}: two poses within one {1000 / rate:.1f} ms sample "
                                   f"({t[k - 1]:.6f} and {t[k]:.6f} s): the mocap stamps are not on a regular grid", frame=k)
        table = np.full((n, 7), np.nan)
        table[slot] = rows
        stamps = np.full(n, np.nan)
        stamps[slot] = t
        df = pd.DataFrame({"frame": np.arange(n, dtype=np.int64), "t": np.where(np.isfinite(stamps), stamps, grid),
                           "t_file": stamps})
        for j, c in enumerate(("x", "y", "z", "qx", "qy", "qz", "qw")):
            df[c] = table[:, j]
        take.rigid_bodies[name] = df[["frame", "t", "t_file", "x", "y", "z", "qx", "qy", "qz", "qw"]]
    return take


def _servo(reader, path: Path, topic: str, joint: str | None) -> pd.DataFrame:
    conns = _connections(reader, path, topic, (JOINT_TYPE,), "servo")
    t, deg = [], []
    for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        names, pos = list(msg.name), np.asarray(msg.position, dtype=np.float64)
        if joint is not None:
            if joint not in names:
                raise InputError(path, f"topic {topic!r}: no joint {joint!r} in the JointState (it names {', '.join(map(repr, names)) or 'none'})", frame=i)
            k = names.index(joint)
        elif pos.size == 1:
            k = 0
        else:
            raise InputError(path, f"topic {topic!r}: the JointState names {len(names)} joints ({', '.join(map(repr, names))}); "
                                   "say which one is the servo", frame=i)
        if k >= pos.size or not math.isfinite(pos[k]):
            raise InputError(path, f"topic {topic!r}: joint {names[k] if k < len(names) else k!r} has no finite position", frame=i)
        t.append(_stamp(msg))
        deg.append(math.degrees(pos[k]))
    if not t:
        raise InputError(path, f"servo: topic {topic!r} holds no message")
    t = np.array(t)
    _increasing(path, topic, t)
    return pd.DataFrame({"t": t, "goal_deg": np.full(t.size, np.nan), "present_deg": np.array(deg)})


def read_bag_take(path: str | Path, topics: dict[str, str], *, servo_joint: str | None = None) -> BagTake:
    """The take in the rosbag2 folder ``path``; ``topics`` maps roles to topics: "cam0" (required),
    "cam1", "tip" (required), "base", "servo" (session.json's rosbag.topics). InputError naming the
    bag, topic and message for anything missing or malformed."""
    path = Path(path)
    unknown = sorted(set(topics) - set(ROLES))
    if unknown:
        raise InputError(path, f"rosbag topics: unknown role(s) {', '.join(unknown)} (known: {', '.join(ROLES)})")
    for need in ("cam0", "tip"):
        if not topics.get(need):
            raise InputError(path, f"rosbag topics: {need!r} must name a topic")
    cams = {c: BagCamera(path, topics[c]) for c in ("cam0", "cam1") if topics.get(c)}
    reader = _open(path)
    try:
        bodies = {role: _poses(reader, path, topics[role], role) for role in ("tip", "base") if topics.get(role)}
        servo = _servo(reader, path, topics["servo"], servo_joint) if topics.get("servo") else None
    finally:
        reader.close()
    return BagTake(path=path, storage=_storage(path), cameras=cams, mocap=_mocap_take(path, bodies, topics), servo=servo)


def rosbag_spec(session_json: Path, spec) -> tuple[Path, dict[str, str], str | None, dict[str, float], dict[str, float]]:
    """session.json's ``"rosbag": {"path": ..., "topics": {"cam0": ..., "tip": ..., ...}, "servo_joint": ...,
    "exposure_s": ..., "readout_s": ...}`` -> (the bag folder, beside session.json unless absolute; the
    topics by role; the servo's joint name or None; each camera's exposure and rolling-shutter readout
    in s where given: one number for every camera or an object by camera). InputError naming
    session.json and the key that is wrong."""
    sj = Path(session_json)
    if not isinstance(spec, dict):
        raise InputError(sj, f'key rosbag: expected an object such as {{"path": "take_0", "topics": {{"cam0": ...}}}}, got {json.dumps(spec)}')
    unknown = sorted(set(spec) - {"path", "topics", "servo_joint", "exposure_s", "readout_s"})
    if unknown:
        raise InputError(sj, f"key rosbag.{unknown[0]}: unknown (rosbag takes path, topics, servo_joint, exposure_s and readout_s)")
    path = spec.get("path")
    if not isinstance(path, str) or not path.strip():
        raise InputError(sj, f"key rosbag.path: expected the bag folder's name, got {json.dumps(path)}")
    topics = spec.get("topics")
    if not isinstance(topics, dict):
        raise InputError(sj, f'key rosbag.topics: expected an object such as {{"cam0": "/cam0/image_raw/compressed", "tip": ...}}, got {json.dumps(topics)}')
    for role, topic in topics.items():
        if role not in ROLES:
            raise InputError(sj, f"key rosbag.topics.{role}: unknown role (one of {', '.join(ROLES)})")
        if not isinstance(topic, str) or not topic.strip():
            raise InputError(sj, f"key rosbag.topics.{role}: expected a topic name, got {json.dumps(topic)}")
    for need in ("cam0", "tip"):
        if need not in topics:
            raise InputError(sj, f"key rosbag.topics.{need}: missing (a rosbag take needs at least cam0 and tip)")
    joint = spec.get("servo_joint")
    if joint is not None and (not isinstance(joint, str) or not joint.strip()):
        raise InputError(sj, f"key rosbag.servo_joint: expected a joint name, got {json.dumps(joint)}")
    cameras = [c for c in ("cam0", "cam1") if c in topics]
    exposure = _seconds_by_camera(sj, "exposure_s", spec.get("exposure_s"), cameras, zero_ok=False)
    readout = _seconds_by_camera(sj, "readout_s", spec.get("readout_s"), cameras, zero_ok=True)
    bag = Path(path) if Path(path).is_absolute() else sj.parent / path
    if not bag.is_dir():
        raise InputError(bag, f"rosbag folder not found (named in {sj.name})")
    return bag, dict(topics), joint, exposure, readout


def _seconds_by_camera(sj: Path, key: str, value, cameras: list[str], *, zero_ok: bool) -> dict[str, float]:
    """rosbag.<key>: one number of seconds for every camera, or an object by camera."""
    what = "a number of seconds, 0 or more" if zero_ok else "a positive number of seconds"

    def seconds(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v >= 0 if zero_ok else v > 0)

    if value is None:
        return {}
    if seconds(value):
        return {c: float(value) for c in cameras}
    if isinstance(value, dict):
        for cam, v in value.items():
            if cam not in cameras:
                raise InputError(sj, f"key rosbag.{key}.{cam}: no such camera in rosbag.topics ({', '.join(cameras)})")
            if not seconds(v):
                raise InputError(sj, f"key rosbag.{key}.{cam}: expected {what}, got {json.dumps(v)}")
        return {c: float(v) for c, v in value.items()}
    raise InputError(sj, f'key rosbag.{key}: expected seconds or an object such as {{"cam0": 0.01}}, got {json.dumps(value)}')
