"""Servo programmes (goal angle over time) and the servo's own response (present angle).

Each session draws its own mixture of sine sweeps, ramps, smoothed random steps and holds, so
trajectories differ in frequency content, range and dwell times as real recordings do.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

SERVO_MAX_DEG = 180.0  # full rotation of the counter-rotating sockets
SERVO_SLEW_DEG_S = 330.0  # Dynamixel MX-28 no-load speed ~55 rpm
SERVO_TAU_S = 0.04  # position loop response
SERVO_RESOLUTION_DEG = 360.0 / 4096  # MX-28 encoder step
# The sync sweep the recording guide asks for after the flash (docs/recording.md): the finger
# passes the same poses moving both ways, which is what prepare's clock refinement needs.
SYNC_SWEEP_DEG = 120.0
SYNC_SWEEP_DEG_S = 120.0
SYNC_SWEEPS = 2


def _segment(kind: str, n: int, dt: float, start: float, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) * dt
    if kind == "sine":
        freq = rng.uniform(0.05, 0.6)
        amp = rng.uniform(20, 90)
        centre = rng.uniform(amp, SERVO_MAX_DEG - amp) if amp < 90 else 90.0
        phase = np.arcsin(np.clip((start - centre) / amp, -1, 1))
        return centre + amp * np.sin(2 * np.pi * freq * t + phase)
    if kind == "ramp":
        end = rng.uniform(0, SERVO_MAX_DEG)
        return start + (end - start) * np.clip(t / max(t[-1], dt), 0, 1)
    if kind == "steps":
        n_steps = max(1, int(n * dt / rng.uniform(0.6, 2.5)))
        levels = np.concatenate([[start], rng.uniform(0, SERVO_MAX_DEG, n_steps)])
        idx = np.minimum((np.arange(n) * n_steps) // n + 1, n_steps)
        idx[: max(1, n // (4 * n_steps))] = 0
        return gaussian_filter1d(levels[idx], sigma=rng.uniform(0.05, 0.3) / dt, mode="nearest")
    return np.full(n, start)  # hold


def sync_sweep_s(sweeps: int = SYNC_SWEEPS) -> float:
    """How long ``sweeps`` sync sweeps (0 -> SYNC_SWEEP_DEG -> 0 each) last."""
    return sweeps * 2.0 * SYNC_SWEEP_DEG / SYNC_SWEEP_DEG_S


def servo_goal(duration_s: float, dt: float, rng: np.random.Generator, start_s: float = 0.0,
               sync_sweeps: int = 0) -> np.ndarray:
    """Goal angle (deg) on a uniform grid of ``duration_s``; 0 (straight) until ``start_s``, then
    ``sync_sweeps`` triangle sweeps to SYNC_SWEEP_DEG and back, then the session's own programme."""
    n_total = int(np.ceil(duration_s / dt)) + 1
    n_lead = min(n_total, int(start_s / dt))
    out = [np.zeros(n_lead)]
    if sync_sweeps:
        t = np.arange(min(n_total - n_lead, int(round(sync_sweep_s(sync_sweeps) / dt)))) * dt
        phase = (t * SYNC_SWEEP_DEG_S / SYNC_SWEEP_DEG) % 2.0
        out.append(SYNC_SWEEP_DEG * np.where(phase < 1.0, phase, 2.0 - phase))
        n_lead += len(t)
    weights = rng.dirichlet(np.ones(4))  # this session's mixture of segment kinds
    kinds = ["sine", "ramp", "steps", "hold"]
    level, filled = 0.0, n_lead
    while filled < n_total:
        kind = kinds[rng.choice(4, p=_p(weights))]
        seg_s = rng.uniform(0.5, 2.0) if kind == "hold" else rng.uniform(2.0, 8.0)
        n = min(n_total - filled, max(2, int(seg_s / dt)))
        seg = np.clip(_segment(kind, n, dt, level, rng), 0, SERVO_MAX_DEG)
        out.append(seg)
        level, filled = float(seg[-1]), filled + n
    goal = np.concatenate(out)[:n_total]
    return np.round(goal / SERVO_RESOLUTION_DEG) * SERVO_RESOLUTION_DEG


def _p(weights: np.ndarray) -> np.ndarray:
    p = 0.1 + weights
    return p / p.sum()


def servo_present(goal: np.ndarray, dt: float) -> np.ndarray:
    """The servo's present angle: first-order position loop with a slew-rate limit, encoder-quantised."""
    a = 1 - np.exp(-dt / SERVO_TAU_S)
    max_step = SERVO_SLEW_DEG_S * dt
    out = np.empty_like(goal)
    pos = float(goal[0])
    for i, g in enumerate(goal):  # sequential: the slew limit makes it nonlinear
        pos += float(np.clip(a * (g - pos), -max_step, max_step))
        out[i] = pos
    return np.round(out / SERVO_RESOLUTION_DEG) * SERVO_RESOLUTION_DEG
