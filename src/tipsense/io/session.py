"""Resolve a raw session folder into its files and names: session.json (schema
``tipsense.session/1``, every field optional) on top of the defaults of docs/formats.md."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from ..errors import InputError, warn
from ..fsutil import read_json
from .rosbag import rosbag_spec

SCHEMA = "tipsense.session/1"
_CAM_RE = re.compile(r"^(cam\d+)\.(mp4|mkv|h264)$", re.IGNORECASE)


@dataclass
class CameraSource:
    video: Path  # the video file, or the rosbag2 folder holding ``topic``
    pts: Path | None = None
    exposure_s: float | None = None  # None: one frame period (docs/formats.md)
    # A rolling shutter's first row to last (s): row r of H starts its exposure readout_s * r / H
    # after the frame's timestamp; 0: every row at once (a global shutter, or not known)
    readout_s: float = 0.0
    topic: str | None = None  # the image topic, for a camera recorded in a rosbag2


@dataclass
class RosbagSource:
    """session.json's ``rosbag`` block resolved: the bag folder, the topic of each role, the servo's joint."""

    path: Path
    topics: dict[str, str]
    servo_joint: str | None = None


@dataclass
class Session:
    name: str
    path: Path
    cameras: dict[str, CameraSource]
    mocap_file: Path
    tip: str = "tip"
    base: str = "base"
    base_pose: dict | None = None  # {"p": [x, y, z] mm, "q": [qx, qy, qz, qw]} in the booth frame
    servo_file: Path | None = None
    finger: dict = field(default_factory=dict)
    notes: str = ""
    config: dict = field(default_factory=dict)  # session.json as read ({} when absent)
    mocap_units: str | None = None  # "mm" | "m" | "cm" from mocap.units; None: the export's own row
    condition: str | None = None  # what the take did ("free", "contact", ...); None when not said
    recorded: str | None = None  # ISO 8601 start of the recording, when session.json gives one
    rosbag: RosbagSource | None = None  # a take recorded as a rosbag2: cameras, mocap and servo come from it


# --- session.json schema: every key's expected JSON type, checked where the file enters.
MOCAP_UNITS = ("mm", "m", "cm")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_iso_time(v) -> bool:
    try:
        datetime.fromisoformat(v)
    except (TypeError, ValueError):
        return False
    return True


# key -> (test, what the error says was expected)
_OBJECT = (lambda v: isinstance(v, dict), "an object")
_STRING = (lambda v: isinstance(v, str), "a string")
_NONEMPTY = (lambda v: isinstance(v, str) and v.strip() != "", "a non-empty string")
_TOP_KEYS = {
    "schema": _STRING,
    "cameras": (lambda v: isinstance(v, dict) and bool(v), 'a non-empty object such as {"cam0": "cam0.mp4"}'),
    "mocap": (lambda v: isinstance(v, (dict, str)), 'an object such as {"file": "mocap.csv", "tip": "tip"}'),
    "servo": (lambda v: v is None or isinstance(v, str), "a file name or null"),
    "finger": _OBJECT,  # the build's description; its own keys are the lab's (build, marker, ...)
    "notes": _STRING,
    "condition": _NONEMPTY,
    "recorded": (lambda v: isinstance(v, str) and _is_iso_time(v), 'an ISO 8601 time such as "2026-03-01T14:05:00"'),
    "rosbag": _OBJECT,  # its content is checked by tipsense.io.rosbag.rosbag_spec
}
_MOCAP_KEYS = {
    "file": _NONEMPTY,
    "tip": _NONEMPTY,
    "base": _NONEMPTY,
    "base_pose": _OBJECT,  # its content is checked by _valid_base_pose
    "units": (lambda v: v in MOCAP_UNITS, "one of " + ", ".join(f'"{u}"' for u in MOCAP_UNITS)),
}
_CAMERA_KEYS = {
    "video": _NONEMPTY,
    "pts": _NONEMPTY,
    "exposure_s": (lambda v: _is_number(v) and math.isfinite(v) and v > 0, "a positive number of seconds"),
    "readout_s": (lambda v: _is_number(v) and math.isfinite(v) and v >= 0, "a number of seconds, 0 or more"),
}
_FINGER_KEYS = {"build": _STRING, "marker": (lambda v: isinstance(v, bool), "true or false")}


def _check_keys(sj: Path, cfg: dict, schema: dict, prefix: str = "", open_ended: bool = False) -> None:
    """InputError for the first key of a known name holding the wrong type; a warning for unknown
    keys (a typo such as "mocpa" would otherwise be silently ignored), unless ``open_ended``."""
    for key, value in cfg.items():
        rule = schema.get(key)
        if rule is None:
            if not open_ended:
                warn(f"{sj}: unknown key {prefix}{key} (ignored)")
            continue
        test, expected = rule
        if not test(value):
            raise InputError(sj, f"key {prefix}{key}: expected {expected}, got {json.dumps(value)}")


def check_session_json(sj: Path, cfg) -> None:
    """Validate a parsed session.json against the schema of docs/formats.md."""
    if not isinstance(cfg, dict):
        raise InputError(sj, "session.json must hold a JSON object", line=1)
    _check_keys(sj, cfg, _TOP_KEYS)
    schema = cfg.get("schema", SCHEMA)
    if schema != SCHEMA:
        raise InputError(sj, f"unknown schema {schema!r} (this tipsense reads {SCHEMA!r})")
    if isinstance(cfg.get("mocap"), dict):
        _check_keys(sj, cfg["mocap"], _MOCAP_KEYS, "mocap.")
    if isinstance(cfg.get("finger"), dict):
        _check_keys(sj, cfg["finger"], _FINGER_KEYS, "finger.", open_ended=True)
    for name, spec in (cfg.get("cameras") or {}).items():
        if isinstance(spec, dict):
            if "video" not in spec:
                raise InputError(sj, f'key cameras.{name}: expected "video" (the file name), got {json.dumps(spec)}')
            _check_keys(sj, spec, _CAMERA_KEYS, f"cameras.{name}.")
        elif not (isinstance(spec, str) and spec.strip()):
            raise InputError(sj, f'key cameras.{name}: expected a file name or {{"video": ..., "pts": ...}}, '
                                 f"got {json.dumps(spec)}")


def _camera(folder: Path, sj: Path, name: str, spec) -> CameraSource:
    """One camera's files (``spec`` already passed check_session_json)."""
    if isinstance(spec, str):
        spec = {"video": spec}
    video = folder / spec["video"]
    pts = spec.get("pts")
    pts = folder / pts if isinstance(pts, str) else None
    if pts is None and video.suffix.lower() == ".h264" and video.with_suffix(".pts").is_file():
        pts = video.with_suffix(".pts")
    exp = spec.get("exposure_s")
    if not video.is_file():
        raise InputError(video, f"camera {name}: video file not found (named in {sj.name})")
    if pts is not None and not pts.is_file():
        raise InputError(pts, f"camera {name}: pts file not found")
    return CameraSource(video=video, pts=pts, exposure_s=None if exp is None else float(exp),
                        readout_s=float(spec.get("readout_s", 0.0)))


def _valid_base_pose(pose) -> bool:
    def numbers(v, n):
        return isinstance(v, list) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)

    return (isinstance(pose, dict) and numbers(pose.get("p"), 3) and numbers(pose.get("q"), 4)
            and math.hypot(*pose["q"]) > 1e-6)


# Motive writes "Capture Start Time" as "YYYY-MM-DD hh.mm.ss.fff" plus the Windows locale's
# AM/PM marker, which may be English, localised (Hungarian "DE."/"DU."), or absent (24-hour clock).
_MOTIVE_START = re.compile(r"^\s*(\d{4})-(\d{1,2})-(\d{1,2})[ T](\d{1,2})[.:](\d{2})[.:](\d{2})(?:[.,](\d{1,6}))?\s*(.*?)\s*$")
_AM = {"am", "a.m.", "de", "de.", "午前", "上午"}
_PM = {"pm", "p.m.", "du", "du.", "午後", "下午"}


def parse_motive_start_time(text: str | None) -> datetime | None:
    """A Motive take's start as a naive local datetime; None when it is missing, malformed or has
    an AM/PM marker we cannot read (guessing would reorder takes silently)."""
    m = _MOTIVE_START.match(text or "")
    if not m:
        return None
    year, month, day, hour, minute, sec = (int(g) for g in m.groups()[:6])
    frac, marker = m.group(7) or "0", m.group(8).lower()
    if marker in _PM and hour < 12:
        hour += 12
    elif marker in _AM and hour == 12:
        hour = 0
    elif marker and marker not in _AM | _PM:
        return None
    try:
        return datetime(year, month, day, hour, minute, sec, int(frac.ljust(6, "0")))
    except ValueError:
        return None


def recording_start(session: Session, motive_meta: dict) -> str | None:
    """When the take was recorded, as an ISO 8601 string: session.json's "recorded" if given (a
    lab's own clock), else the Motive export's Capture Start Time; None when neither tells."""
    if session.recorded:
        return datetime.fromisoformat(session.recorded).isoformat()
    start = parse_motive_start_time(motive_meta.get("capture_start_time"))
    return None if start is None else start.isoformat()


def load_session(folder: str | Path) -> Session:
    """The resolved session; InputError for a missing folder, video or mocap file, or bad JSON."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "session folder not found")
    sj = folder / "session.json"
    cfg: dict = {}
    if sj.is_file():
        cfg = read_json(sj, missing="session.json")
        check_session_json(sj, cfg)

    if "rosbag" in cfg:
        return _bag_session(folder, sj, cfg)
    cams_cfg = cfg.get("cameras")
    cameras: dict[str, CameraSource] = {}
    if cams_cfg is not None:
        for name, spec in cams_cfg.items():
            cameras[name] = _camera(folder, sj, name, spec)
    else:
        found: dict[str, Path] = {}
        for p in sorted(folder.iterdir()):
            m = _CAM_RE.match(p.name)
            if m and p.is_file():
                cam = m.group(1).lower()
                if cam in found:
                    raise InputError(folder, f"two videos for {cam}: {found[cam].name} and {p.name}; name one in session.json")
                found[cam] = p
        for cam in sorted(found, key=lambda c: int(c[3:])):
            cameras[cam] = _camera(folder, sj, cam, found[cam].name)
    if not cameras:
        raise InputError(folder, "no camera video (expected cam0.mp4, cam0.mkv or cam0.h264 + cam0.pts)")

    mocap = cfg.get("mocap", {})
    if isinstance(mocap, str):
        mocap = {"file": mocap}
    mocap_file = folder / mocap.get("file", "mocap.csv")
    if not mocap_file.is_file():
        raise InputError(mocap_file, "mocap file not found (a Motive CSV export is needed)")
    base_pose = mocap.get("base_pose")
    if base_pose is not None and not _valid_base_pose(base_pose):
        raise InputError(sj, "mocap.base_pose must be {\"p\": [x, y, z] (mm), \"q\": [qx, qy, qz, qw]} "
                             "with finite numbers and a non-zero quaternion")
    servo = cfg.get("servo", "servo.csv" if (folder / "servo.csv").is_file() else None)
    servo_file = None
    if servo:
        servo_file = folder / servo
        if not servo_file.is_file():
            raise InputError(servo_file, f"servo log not found (named in {sj.name})")
    return Session(
        name=folder.resolve().name,
        path=folder,
        cameras=cameras,
        mocap_file=mocap_file,
        tip=str(mocap.get("tip", "tip")),
        base=str(mocap.get("base", "base")),
        base_pose=base_pose,
        servo_file=servo_file,
        finger=dict(cfg.get("finger") or {}),
        notes=str(cfg.get("notes") or ""),
        config=cfg,
        mocap_units=mocap.get("units"),
        condition=cfg.get("condition").strip() if cfg.get("condition") else None,
        recorded=cfg.get("recorded"),
    )


def _bag_session(folder: Path, sj: Path, cfg: dict) -> Session:
    """A session whose take is a rosbag2 (session.json's ``rosbag`` block): its cameras and mocap
    are topics of the bag, so session.json names no video, mocap file or servo log beside it."""
    for key in ("cameras", "mocap", "servo"):
        if key in cfg and not (key == "mocap" and isinstance(cfg[key], dict) and set(cfg[key]) <= {"base_pose"}):
            raise InputError(sj, f"key {key}: a session with a rosbag takes its {key} from the bag's topics "
                                 f"(rosbag.topics; only mocap.base_pose may stand beside it, for a bag without a base body)")
    bag, topics, joint, exposure, readout = rosbag_spec(sj, cfg["rosbag"])
    base_pose = (cfg.get("mocap") or {}).get("base_pose")
    if base_pose is not None and not _valid_base_pose(base_pose):
        raise InputError(sj, "mocap.base_pose must be {\"p\": [x, y, z] (mm), \"q\": [qx, qy, qz, qw]} "
                             "with finite numbers and a non-zero quaternion")
    cameras = {cam: CameraSource(video=bag, exposure_s=exposure.get(cam), readout_s=readout.get(cam, 0.0), topic=topics[cam])
               for cam in ("cam0", "cam1") if cam in topics}
    return Session(
        name=folder.resolve().name, path=folder, cameras=cameras, mocap_file=bag, tip="tip",
        base="base", base_pose=base_pose, finger=dict(cfg.get("finger") or {}),
        notes=str(cfg.get("notes") or ""), config=cfg,
        condition=cfg.get("condition").strip() if cfg.get("condition") else None, recorded=cfg.get("recorded"),
        rosbag=RosbagSource(path=bag, topics=topics, servo_joint=joint),
    )
