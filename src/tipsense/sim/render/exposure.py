"""From a take's shape history to what each frame is drawn from: the shapes at a few instants over
the frame's readout and exposure (the renderer interpolates between them per point and picture row:
rolling shutter, and the motion over each row's exposure), and at most how many instants of the
exposure its motion blur averages (one when the finger is still; each pixel takes as many of them
as its own motion needs, see the renderer's last pass).

The Pi camera's sensor (IMX219) reads its rows one after the other: in the full-field 2x2 binned mode
(1640x1232, at most 41.85 frames/s) the 1232 rows take about 1232 / 1260 lines of its shortest
frame, 23 ms, and the ISP scales that to 480x360. A row is exposed for the take's exposure (8-30 ms)
ending when it is read, so a frame spans its readout plus one exposure: 31-53 ms, more than the
33 ms between frames. The frame's timestamp is the start of its first row's exposure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..shape import tube_frames
from .lens import focal_px

READOUT_S = 0.023  # first row to last, IMX219 full-field binned mode (see above)
TIME_SAMPLES = 5  # shapes per frame over its readout and exposure (the renderer is linear between them)
BLUR_PX_PER_TAP = 1.5  # the blur averages one instant of the exposure per this much image motion (bilinear
MAX_BLUR_TAPS = 6  # reads between them; past 6 taps the steps of a 9 px smear still blend)
CAMERA_TUBE = {"cam0": 0, "cam1": 1}
SOCKET_SENSE = {"cam0": 1.0, "cam1": -1.0}  # the gears turn the two sockets in opposite senses


@dataclass
class FrameShapes:
    """One frame's shapes of one tube: ``data`` (K, 3, M, 4) float32 rows per instant k and station m
    (position and the socket's turn in rad; the tube frame's x axis and the body curvature kx; its y
    axis and ky), instants ``dt_s`` apart from the frame's start; ``blur_taps``: the most instants
    of a row's exposure the motion blur averages at any pixel."""

    data: np.ndarray
    dt_s: float
    blur_taps: int
    exposure_s: float
    readout_s: float


def tube_texture(strains: np.ndarray, socket_deg: np.ndarray, build, cam: str) -> np.ndarray:
    """(N, 3, M, 4) float32: the renderer's rows (see ``FrameShapes``) for N shapes of ``cam``'s tube."""
    R, p, k = tube_frames(strains, build)
    tube = CAMERA_TUBE[cam]
    R, p = R[:, tube], p[:, tube]
    n, m = p.shape[:2]
    turn = np.radians(np.asarray(socket_deg, float)) * SOCKET_SENSE[cam]
    out = np.empty((n, 3, m, 4), np.float32)
    out[:, 0, :, :3] = p
    out[:, 0, :, 3] = turn[:, None]
    out[:, 1, :, :3] = R[..., 0]
    out[:, 1, :, 3] = k[..., 0]
    out[:, 2, :, :3] = R[..., 1]
    out[:, 2, :, 3] = k[..., 1]
    return out


def sample_times(t: np.ndarray, exposure_s: float, readout_s: float = READOUT_S) -> np.ndarray:
    """(N, K) instants of each frame's shapes, from the first row's exposure start to the last row's end."""
    return np.asarray(t, float)[:, None] + np.linspace(0.0, readout_s + exposure_s, TIME_SAMPLES)


def blur_taps(data: np.ndarray, dt_s: float, exposure_s: float, focal_px: float, build) -> np.ndarray:
    """(N,) the most blur taps per frame from (N, K, 3, M, 4) shapes: the image motion over one exposure (the
    camera's turn and shift against the tube, and the lattice sliding with the socket's turn), one
    tap per ``BLUR_PX_PER_TAP`` of it."""
    a = min(exposure_s / dt_s, data.shape[1] - 1) if dt_s > 0 else 0.0
    k0 = min(int(a), data.shape[1] - 2) if data.shape[1] > 1 else 0
    frac = a - k0
    first = data[:, 0]
    later = data[:, k0] * (1 - frac) + data[:, min(k0 + 1, data.shape[1] - 1)] * frac
    # the top's (camera's) turn: the angle of R0^T R1 from its trace, with R = (x, y, x cross y)
    x0, y0, x1, y1 = first[:, 1, -1, :3], first[:, 2, -1, :3], later[:, 1, -1, :3], later[:, 2, -1, :3]
    trace = np.sum(x0 * x1, 1) + np.sum(y0 * y1, 1) + np.sum(np.cross(x0, y0) * np.cross(x1, y1), 1)
    turn = np.arccos(np.clip((trace - 1) / 2, -1, 1))
    shift = np.linalg.norm(later[:, 0, -1, :3] - first[:, 0, -1, :3], axis=1) / build.length_mm
    lattice = np.abs(later[:, 0, 0, 3] - first[:, 0, 0, 3]) * build.inner_radius_mm / build.length_mm
    blur_px = focal_px * (turn + shift + lattice)
    return np.clip(np.ceil(blur_px / BLUR_PX_PER_TAP), 1, MAX_BLUR_TAPS).astype(int)


def take_shapes(shape_at, socket_at, t: np.ndarray, exposure_s: float, build, cam: str, width: int,
                readout_s: float = READOUT_S):
    """Every frame's ``FrameShapes`` for frames starting at host times ``t``: ``shape_at(times)`` gives
    the loaded strains first (the recorder's seam), ``socket_at(times)`` the socket's angle (deg);
    ``readout_s`` from the first row to the last (0: a global shutter)."""
    times = sample_times(t, exposure_s, readout_s).ravel()
    # a frame spans more than the time between frames: asked in time order, so a shape history that is
    # integrated over time (the loads' dynamics) can be read forward
    order = np.argsort(times, kind="stable")
    strains = shape_at(times[order])[0][np.argsort(order, kind="stable")]
    data = tube_texture(strains, socket_at(times), build, cam).reshape(len(t), TIME_SAMPLES, 3, -1, 4)
    dt = (readout_s + exposure_s) / (TIME_SAMPLES - 1)
    taps = blur_taps(data, dt, exposure_s, focal_px(width), build)
    return [FrameShapes(data[i], dt, int(taps[i]), exposure_s, readout_s) for i in range(len(t))]


def still_shapes(strains: np.ndarray, socket_deg: float, build, cam: str) -> FrameShapes:
    """A frame of a finger held still in one shape ((S, 3) strains) with its socket at ``socket_deg``."""
    data = tube_texture(np.asarray(strains, float)[None], np.array([socket_deg]), build, cam)
    return FrameShapes(data, 0.0, 1, 0.02, 0.0)

