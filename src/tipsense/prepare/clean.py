"""Mocap cleaning and resampling (seed 3.2.1): fill single dropouts, express the tip in the base
frame, smooth and subsample each tracked stretch, and give every camera frame its pose.

Pure numpy/scipy on arrays; positions in mm, quaternions ``qx, qy, qz, qw`` (scipy's order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import Akima1DInterpolator
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp

from .sync import runs_of

# Seed: "1D Gaussian filter with kernel size 3". radius=1 gives exactly 3 taps; with sigma = 1
# sample they are (0.274, 0.452, 0.274): white mocap noise drops to 0.60 of its std while a 1 Hz
# motion sampled at 60 Hz loses only 0.3 % of its amplitude, so noise, not bias, stays the floor.
SMOOTH_SIGMA = 1.0
SMOOTH_RADIUS = 1
SUBSAMPLE = 2
# A static base moves less than this over the take, else use it per sample. The spread is taken
# over means of STATIC_BASE_BLOCK consecutive samples: a booth's jitter averages out there and a
# real movement (the rig bumped or carried) does not. Single samples mistook jitter for movement:
# 0.2 deg of orientation jitter per axis puts 5 % of samples 0.56 deg off, and the per-sample base
# then added 0.3 mm of noise to every label through the ~100 mm lever arm.
STATIC_BASE_MM = 0.5
STATIC_BASE_DEG = 0.3
STATIC_BASE_BLOCK = 30


def fill_single_gaps(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Fill isolated untracked samples (tracked on both sides) by linear interpolation and SLERP.

    Mocap samples are evenly spaced, so the midpoint of the neighbours is the linear interpolant.
    Longer gaps are left NaN: guessing through them would invent labels. Returns the count filled.
    """
    pos = np.array(pos, dtype=np.float64)
    quat = np.array(quat, dtype=np.float64)
    bad = ~np.all(np.isfinite(pos), axis=1) | ~np.all(np.isfinite(quat), axis=1)
    singles = [a for a, b in runs_of(bad) if b - a == 1 and a > 0 and b < len(bad)]
    if not singles:
        return pos, quat, 0
    idx = np.array(singles)
    pos[idx] = 0.5 * (pos[idx - 1] + pos[idx + 1])
    for i in idx:
        slerp = Slerp([0.0, 1.0], Rotation.from_quat(quat[[i - 1, i + 1]]))
        quat[i] = slerp([0.5]).as_quat()[0]
    return pos, quat, len(singles)


@dataclass
class BasePose:
    """The base frame B in the booth frame: per sample (N,) or one static pose."""

    p: np.ndarray  # (3,) or (N, 3) mm
    rot: Rotation  # one or N rotations, base -> booth
    static: bool
    spread_mm: float
    spread_deg: float
    source: str  # "rigid body (mean)", "rigid body (per sample)", "session.json base_pose"


def base_pose_from_body(pos: np.ndarray, quat: np.ndarray) -> BasePose:
    """Choose between the base body's robust mean pose and its per-sample pose.

    For a base fixed in the booth the per-sample pose adds the base body's own noise to every
    label, and its orientation noise is amplified by the ~100 mm lever arm to the tip (0.1 deg is
    already 0.17 mm), while the median/mean over thousands of samples has almost none. So a base
    that stays within STATIC_BASE_MM / STATIC_BASE_DEG is taken as its robust mean; a base that
    really moves (a bumped or carried rig) is used per sample, noise and all.
    """
    ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
    if ok.sum() < 1:
        raise ValueError("base rigid body is never tracked")
    p_ok, q_ok = pos[ok], quat[ok]
    p_med = np.median(p_ok, axis=0)
    d = np.linalg.norm(p_ok - p_med, axis=1)
    r_all = Rotation.from_quat(q_ok)
    r_mean = r_all.mean()
    rotvec = (r_mean.inv() * r_all).as_rotvec()  # small: averaging its components is averaging rotations
    ang = np.degrees(np.linalg.norm(rotvec, axis=1))
    spread_mm = float(np.percentile(np.linalg.norm(_block_means(p_ok - p_med), axis=1), 95))
    spread_deg = float(np.percentile(np.degrees(np.linalg.norm(_block_means(rotvec), axis=1)), 95))
    if spread_mm <= STATIC_BASE_MM and spread_deg <= STATIC_BASE_DEG:
        # Trim the worst 5 % (marker swaps, reflections) before averaging.
        keep = (d <= np.percentile(d, 95)) & (ang <= np.percentile(ang, 95))
        return BasePose(
            p=p_ok[keep].mean(axis=0),
            rot=r_all[keep].mean(),
            static=True,
            spread_mm=spread_mm,
            spread_deg=spread_deg,
            source="rigid body (robust mean)",
        )
    return BasePose(p=pos, rot=None, static=False, spread_mm=spread_mm, spread_deg=spread_deg, source="rigid body (per sample)")  # type: ignore[arg-type]


def _block_means(x: np.ndarray, block: int = STATIC_BASE_BLOCK) -> np.ndarray:
    """Means of consecutive blocks of ``block`` rows (the last, shorter one included)."""
    starts = np.arange(0, len(x), block)
    return np.add.reduceat(x, starts, axis=0) / np.diff(np.append(starts, len(x)))[:, None]


def base_pose_fixed(p, q) -> BasePose:
    return BasePose(p=np.asarray(p, dtype=np.float64), rot=Rotation.from_quat(q), static=True, spread_mm=0.0, spread_deg=0.0, source="session.json base_pose")


def to_base_frame(tip_pos: np.ndarray, tip_quat: np.ndarray, base: BasePose, base_quat: np.ndarray | None = None):
    """Tip pose in the base frame B: p_B = R_base^T (p - p_base), q_B = q_base^-1 q_tip.

    Untracked tip samples (NaN) stay NaN; with a per-sample base, so do samples where the base
    is untracked.
    """
    n = len(tip_pos)
    ok = np.all(np.isfinite(tip_pos), axis=1) & np.all(np.isfinite(tip_quat), axis=1)
    if base.static:
        r_inv = base.rot.inv()
        p_b = np.full((n, 3), np.nan)
        q_b = np.full((n, 4), np.nan)
        if ok.any():
            p_b[ok] = r_inv.apply(tip_pos[ok] - base.p)
            q_b[ok] = (r_inv * Rotation.from_quat(tip_quat[ok])).as_quat()
        return p_b, q_b
    ok &= np.all(np.isfinite(base.p), axis=1) & np.all(np.isfinite(base_quat), axis=1)
    p_b = np.full((n, 3), np.nan)
    q_b = np.full((n, 4), np.nan)
    if ok.any():
        r_inv = Rotation.from_quat(base_quat[ok]).inv()
        p_b[ok] = r_inv.apply(tip_pos[ok] - base.p[ok])
        q_b[ok] = (r_inv * Rotation.from_quat(tip_quat[ok])).as_quat()
    return p_b, q_b


def _continuous(quat: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions lie in the same hemisphere (q and -q are one pose)."""
    q = quat.copy()
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


@dataclass
class Segment:
    """One stretch of consecutive tracked samples, smoothed and subsampled."""

    t: np.ndarray  # retained sample times (mocap s)
    p: np.ndarray
    q: np.ndarray
    t_start: float  # first and last tracked sample of the stretch
    t_end: float


def smooth_segments(t: np.ndarray, pos: np.ndarray, quat: np.ndarray, *, sigma: float = SMOOTH_SIGMA, factor: int = SUBSAMPLE) -> list[Segment]:
    """Smooth each tracked stretch with the 3-tap Gaussian and keep every ``factor``-th sample.

    Stretches are filtered separately so no sample is ever smoothed with one across a gap
    (``mode="nearest"`` at the ends). The last sample of a stretch is kept too, so frames right
    up to the edge of a gap are interpolated, never extrapolated. Quaternions are smoothed
    componentwise after a sign fix and renormalised: between neighbouring samples rotations
    differ by well under a degree, where this equals a proper rotation average.
    """
    ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
    out = []
    for a, b in runs_of(ok):
        if b - a < 2:
            continue  # one lone sample between gaps: too little to trust or interpolate
        p = gaussian_filter1d(pos[a:b], sigma, axis=0, mode="nearest", radius=SMOOTH_RADIUS)
        q = gaussian_filter1d(_continuous(quat[a:b]), sigma, axis=0, mode="nearest", radius=SMOOTH_RADIUS)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        keep = np.arange(0, b - a, factor)
        if keep[-1] != b - a - 1:
            keep = np.append(keep, b - a - 1)
        out.append(Segment(t=t[a:b][keep], p=p[keep], q=q[keep], t_start=float(t[a]), t_end=float(t[b - 1])))
    return out


# Positions between the kept samples: Akima's piecewise cubic. After subsampling the samples are
# 33 ms apart, and a line between them cuts the corners of a quick push (the demo study's push take
# s003, prepared at the true offset: labels 0.211 mm RMS from the truth with lines, 0.135 mm with
# Akima, whose cubic stays local and does not ring). A natural cubic spline was as good on pushes
# but passes more mocap noise on slow takes (a free take's truth with 0.1 mm of noise added:
# lines 0.088, spline 0.097, Akima 0.093 mm).
AKIMA_MIN_SAMPLES = 5


def resample(frame_t: np.ndarray, segments: list[Segment]):
    """Pose at each frame's (mocap-clock) time: Akima's cubic for position (linear on stretches
    of fewer than AKIMA_MIN_SAMPLES samples), SLERP for orientation.

    Returns (pos (N,3), quat (N,4), inside (N,) bool); frames outside every stretch get NaN.
    """
    n = frame_t.size
    p = np.full((n, 3), np.nan)
    q = np.full((n, 4), np.nan)
    inside = np.zeros(n, dtype=bool)
    for s in segments:
        m = (frame_t >= s.t_start) & (frame_t <= s.t_end)
        if not m.any():
            continue
        tt = frame_t[m]
        if s.t.size >= AKIMA_MIN_SAMPLES:
            p[m] = Akima1DInterpolator(s.t, s.p, axis=0)(tt)
        else:
            p[m] = np.stack([np.interp(tt, s.t, s.p[:, c]) for c in range(3)], axis=1)
        q[m] = Slerp(s.t, Rotation.from_quat(s.q))(tt).as_quat()
        inside |= m
    return p, q, inside


def nearest_distance(frame_t: np.ndarray, segments: list[Segment]) -> np.ndarray:
    """Distance (s) from each frame time to the nearest retained mocap sample."""
    if not segments:
        return np.full(frame_t.size, np.inf)
    ts = np.concatenate([s.t for s in segments])
    j = np.clip(np.searchsorted(ts, frame_t), 1, max(ts.size - 1, 1))
    if ts.size == 1:
        return np.abs(frame_t - ts[0])
    return np.minimum(np.abs(frame_t - ts[j - 1]), np.abs(ts[j] - frame_t))
