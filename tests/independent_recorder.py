"""A recorder that shares nothing with the digital twin's renderer: it draws what a camera in the tip
sees with plain numpy (a textured base plate and a bright socket that slide and zoom as the tip moves,
a fixed vignette of the tube wall, exposure blur, sensor noise, a flood-light flash) from a known tip
trajectory, and writes a raw session as a rig would: one camera at 30 fps (H.264 MP4, host clock), a
Motive CSV at 60 Hz (mocap clock, blackout during the flash), no servo log.

Its pictures are deliberately unlike the twin's, so a sync that works here does not rely on what the
twin's pictures look like. ``truth`` holds the clock offset (t_host = t_mocap + offset).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.spatial.transform import Rotation

from tipsense.io.videowrite import VideoWriter
from tipsense.sim.mocap import write_motive_csv

PX_PER_MM = 2.0  # how far the base plate slides in the picture per mm of tip motion


@dataclass
class RecordedTake:
    folder: Path
    offset_s: float  # t_host = t_mocap + offset_s
    frame_t: np.ndarray  # host s, exposure starts
    exposure_s: float
    flash_host_s: tuple[float, float]  # light on, light off (host clock)


def tip_path(seed: int, motion_scale: float = 1.0):
    """p(t) (mm, base frame, t in s of the take) for a smooth wandering tip with pauses: sums of
    sines with random frequencies and phases, switched on and off by a slow envelope."""
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(0.15, 1.1, (3, 3))
    phases = rng.uniform(0, 2 * np.pi, (3, 3))
    amps = np.array([[9.0, 5.0, 3.0], [6.0, 4.0, 2.0], [1.5, 1.0, 0.5]]) * rng.uniform(0.7, 1.3, (3, 3))
    pause_f, pause_ph = rng.uniform(0.05, 0.12), rng.uniform(0, 2 * np.pi)

    def p(t):
        t = np.asarray(t, dtype=np.float64)[..., None, None]
        wave = (amps * np.sin(2 * np.pi * freqs * t + phases)).sum(axis=-1)
        # the envelope holds the tip still for a while now and then (0.3 of the time or so)
        env = np.clip(1.6 * np.sin(2 * np.pi * pause_f * t[..., 0, 0] + pause_ph) + 0.8, 0.0, 1.0)[..., None]
        return motion_scale * env * wave + np.array([0.0, 0.0, 95.0])

    return p


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A base plate larger than the view: blotches and fine grain, grey 20-140."""
    big = gaussian_filter(rng.normal(0, 1, (3 * h, 3 * w)), 6.0) * 25 + gaussian_filter(rng.normal(0, 1, (3 * h, 3 * w)), 1.5) * 12
    return np.clip(80 + big, 20, 140)


class _Camera:
    """The camera's fixed pixel grid and vignette (computed once a take, not once a view)."""

    def __init__(self, h: int, w: int):
        self.h, self.w = h, w
        self.yy, self.xx = np.mgrid[0:h, 0:w].astype(np.float64)
        self.dx, self.dy = self.xx - w / 2, self.yy - h / 2
        r = np.hypot(self.dx / (w / 2), self.dy / (h / 2))
        self.vignette = np.clip(1.25 - 0.6 * r**2, 0.2, 1.0)

    def view(self, tex: np.ndarray, p: np.ndarray) -> np.ndarray:
        """What the camera sees with the tip at p (mm): the plate slid by the tip's x, y and zoomed
        by z, a bright round socket on it, inside a dark vignette."""
        h, w = self.h, self.w
        zoom = 95.0 / p[2]
        cx, cy = w / 2 - PX_PER_MM * p[0], h / 2 - PX_PER_MM * p[1]
        u = self.dx / zoom + tex.shape[1] / 2 + PX_PER_MM * p[0]
        v = self.dy / zoom + tex.shape[0] / 2 + PX_PER_MM * p[1]
        img = map_coordinates(tex, [v, u], order=1, mode="nearest")
        socket = np.exp(-(((self.xx - cx) ** 2 + (self.yy - cy) ** 2) / (2 * (0.09 * w * zoom) ** 2)))
        img = img + 110 * socket
        return img * self.vignette


def record_take(folder: Path, *, seed: int, offset_s: float, seconds: float = 20.0, fps: float = 30.0,
                mocap_hz: float = 60.0, size: tuple[int, int] = (160, 120), exposure_s: float = 0.010,
                motion_scale: float = 1.0, mocap_lead_s: float = 0.3, crf: int = 20) -> RecordedTake:
    """Write ``folder`` (cam0.mp4, mocap.csv, session.json, truth/truth.json) for one take; see the
    module doc. The mocap starts ``mocap_lead_s`` before the camera; its clock starts at 0 (Motive's
    Time column), the camera's at ``offset_s + mocap_lead_s`` on the host clock."""
    folder = Path(folder)
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1000 + seed)
    w, h = size
    path = tip_path(seed, motion_scale)
    tex = _texture(rng, h, w)
    camera = _Camera(h, w)
    # The camera's host clock: frames every 1/fps with a little timestamp jitter, the flash lit
    # from 1.0 s into the take for 0.6 s (start and end fall anywhere inside an exposure).
    n = int(seconds * fps)
    host_t0 = offset_s + mocap_lead_s
    frame_t = host_t0 + np.arange(n) / fps + rng.normal(0, 0.0003, n)
    flash_on = host_t0 + 1.0 + rng.uniform(0, 1 / fps)
    flash_off = flash_on + 0.6 + rng.uniform(0, 1 / fps)
    subs = (np.arange(5) + 0.5) / 5 * exposure_s  # the exposure, integrated over five instants
    with VideoWriter(folder / "cam0.mp4", w, h, fps, crf=crf) as vw:
        for t in frame_t:
            img = np.mean([camera.view(tex, path(t + s - host_t0)) for s in subs], axis=0)
            lit = max(0.0, min(t + exposure_s, flash_off) - max(t, flash_on)) / exposure_s
            img = img + lit * 600.0 + rng.normal(0, 1.5, img.shape)
            grey = np.clip(img, 0, 255)
            rgb = np.stack([grey, grey * 0.97, grey * 0.92], axis=-1).round().astype(np.uint8)
            vw.write(rgb, t)
    # The mocap's clock: samples at k / rate from its own zero, t_host = t_mocap + offset.
    m = int((seconds + mocap_lead_s + 0.3) * mocap_hz)
    t_m = np.arange(m) / mocap_hz
    t_on_host = t_m + offset_s
    p_B = path(t_on_host - host_t0) + rng.normal(0, 0.08, (m, 3))
    base_q = Rotation.from_euler("x", -90, degrees=True)  # B's +z up the finger -> the booth's +y (Motive is y-up)
    base_p = np.array([120.0, 810.0, -40.0])
    tip_p = base_p + base_q.apply(p_B)
    tip_q = (base_q * Rotation.from_rotvec(np.column_stack([p_B[:, 1], -p_B[:, 0], 0 * p_B[:, 0]]) * 0.01)).as_quat()
    blind = (t_on_host >= flash_on - 0.004) & (t_on_host <= flash_off + 0.004)  # the flood light blinds the booth
    tip_tracked = ~blind & (rng.random(m) > 0.01)
    base_tracked = ~blind
    err = np.full(m, 0.12)
    write_motive_csv(
        folder / "mocap.csv", rate_hz=mocap_hz, units="Millimeters", take_name=f"independent_{seed}",
        start_time="2026-12-24 09.00.00.000 AM", rng=rng,
        bodies={"tip": (tip_p, tip_q, err, tip_tracked),
                "base": (np.tile(base_p, (m, 1)), np.tile(base_q.as_quat(), (m, 1)), err, base_tracked)},
    )
    session = {"schema": "tipsense.session/1", "cameras": {"cam0": {"video": "cam0.mp4", "exposure_s": exposure_s}},
               "notes": "written by tests/independent_recorder.py"}
    (folder / "session.json").write_text(json.dumps(session, indent=2))
    (folder / "truth").mkdir()
    (folder / "truth" / "truth.json").write_text(json.dumps({"mocap_to_host_s": offset_s, "recorder": "independent"}))
    return RecordedTake(folder=folder, offset_s=offset_s, frame_t=frame_t, exposure_s=exposure_s,
                        flash_host_s=(float(flash_on), float(flash_off)))
