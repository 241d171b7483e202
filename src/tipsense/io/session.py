"""Resolve a raw session folder into its files and names: session.json (schema
``tipsense.session/1``, every field optional) on top of the defaults of docs/formats.md."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..fsutil import read_json

SCHEMA = "tipsense.session/1"
_CAM_RE = re.compile(r"^(cam\d+)\.(mp4|mkv|h264)$", re.IGNORECASE)


@dataclass
class CameraSource:
    video: Path
    pts: Path | None = None
    exposure_s: float | None = None  # None: one frame period (docs/formats.md)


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


def _camera(folder: Path, sj: Path, name: str, spec) -> CameraSource:
    if isinstance(spec, str):
        spec = {"video": spec}
    if not isinstance(spec, dict) or not isinstance(spec.get("video"), str):
        raise InputError(sj, f"cameras.{name}: expected a file name or {{\"video\": ..., \"pts\": ...}}")
    video = folder / spec["video"]
    pts = spec.get("pts")
    pts = folder / pts if isinstance(pts, str) else None
    if pts is None and video.suffix.lower() == ".h264" and video.with_suffix(".pts").is_file():
        pts = video.with_suffix(".pts")
    exp = spec.get("exposure_s")
    if exp is not None and (not isinstance(exp, (int, float)) or exp <= 0):
        raise InputError(sj, f"cameras.{name}.exposure_s must be a positive number of seconds, got {exp!r}")
    if not video.is_file():
        raise InputError(video, f"camera {name}: video file not found (named in {sj.name})")
    if pts is not None and not pts.is_file():
        raise InputError(pts, f"camera {name}: pts file not found")
    return CameraSource(video=video, pts=pts, exposure_s=None if exp is None else float(exp))


def _valid_base_pose(pose) -> bool:
    def numbers(v, n):
        return isinstance(v, list) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)

    return (isinstance(pose, dict) and numbers(pose.get("p"), 3) and numbers(pose.get("q"), 4)
            and math.hypot(*pose["q"]) > 1e-6)


def load_session(folder: str | Path) -> Session:
    """The resolved session; InputError for a missing folder, video or mocap file, or bad JSON."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "session folder not found")
    sj = folder / "session.json"
    cfg: dict = {}
    if sj.is_file():
        cfg = read_json(sj, missing="session.json")
        if not isinstance(cfg, dict):
            raise InputError(sj, "session.json must hold a JSON object", line=1)
        schema = cfg.get("schema", SCHEMA)
        if schema != SCHEMA:
            raise InputError(sj, f"unknown schema {schema!r} (this tipsense reads {SCHEMA!r})")

    cams_cfg = cfg.get("cameras")
    cameras: dict[str, CameraSource] = {}
    if cams_cfg is not None:
        if not isinstance(cams_cfg, dict) or not cams_cfg:
            raise InputError(sj, "cameras must be an object such as {\"cam0\": \"cam0.mp4\"}")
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
    if not isinstance(mocap, dict):
        raise InputError(sj, "mocap must be an object such as {\"file\": \"mocap.csv\", \"tip\": \"tip\"}")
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
    )
