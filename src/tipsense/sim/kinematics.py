"""Finger geometry and bending physics: from a servo-angle history to the tip pose in base frame B.

The finger is two HSA tubes bent as one constant-curvature arc in the x-z plane (the standard
reduced-order model of soft continuum robots). What makes the servo angle alone insufficient, as in
real HSAs, is modelled explicitly: a play (backlash) hysteresis operator, a first-order
viscoelastic lag, slow creep over the session and a permanent set that grows with wear.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

TUBE_LENGTH_MM = 101.6  # seed paper, section 3.1.1
TUBE_OUTER_DIAMETER_MM = 25.6  # seed paper


@dataclass(frozen=True)
class Build:
    """One physical finger: geometry, bending gain and camera mounting (all drawn per build)."""

    name: str
    length_mm: float = TUBE_LENGTH_MM
    outer_radius_mm: float = TUBE_OUTER_DIAMETER_MM / 2
    wall_mm: float = 2.4  # printed FPU wall; sets the inner radius the camera sees
    spacing_mm: float = 27.0  # tube centre to tube centre along y
    tip_offset_mm: float = 12.0  # rigid tip piece: top of the tube to the tip rigid body's pivot
    bend_gain_deg: float = 70.0  # static bend at 180 deg of servo, before wear
    bend_exponent: float = 1.15  # >1: the finger is stiffer at small angles (slack in the gears)
    hysteresis_deg: float = 8.0  # play width on the servo angle (loading vs unloading)
    lag_tau_s: float = 0.3  # viscoelastic time constant of curvature following the servo
    creep_fraction: float = 0.04  # extra bend after holding a load for long (relative)
    creep_tau_s: float = 25.0
    extension_per_rad: float = 0.02  # axial extension (relative) per radian of bend
    y_drift_mm: float = 1.2  # out-of-plane tip drift at full bend (sign: build-specific)
    twist_deg: float = 2.5  # tip twist about z at full bend
    pattern_phase: float = 0.0  # angular phase of the auxetic lattice, rad
    cam_offset_mm: tuple = (0.0, 0.0)  # camera position offset in the tube cross-section (x, y)
    cam_tilt_deg: tuple = (0.0, 0.0)  # camera tilt about its x and y axes
    cam_roll_deg: float = 0.0  # camera roll about its optical axis

    @property
    def inner_radius_mm(self) -> float:
        return self.outer_radius_mm - self.wall_mm

    def to_dict(self) -> dict:
        return asdict(self)


def draw_build(rng: np.random.Generator, name: str) -> Build:
    """A finger build: printing and assembly differ slightly from one finger to the next."""
    return Build(
        name=name,
        outer_radius_mm=float(rng.uniform(12.6, 13.0)),
        wall_mm=float(rng.uniform(2.2, 2.6)),
        spacing_mm=float(rng.uniform(26.5, 27.5)),
        tip_offset_mm=float(rng.uniform(10.0, 14.0)),
        bend_gain_deg=float(rng.uniform(60.0, 80.0)),
        bend_exponent=float(rng.uniform(1.05, 1.3)),
        hysteresis_deg=float(rng.uniform(5.0, 12.0)),
        lag_tau_s=float(rng.uniform(0.2, 0.45)),
        creep_fraction=float(rng.uniform(0.02, 0.06)),
        creep_tau_s=float(rng.uniform(15.0, 40.0)),
        extension_per_rad=float(rng.uniform(0.01, 0.03)),
        y_drift_mm=float(rng.choice([-1, 1]) * rng.uniform(0.5, 2.0)),
        twist_deg=float(rng.choice([-1, 1]) * rng.uniform(1.0, 4.0)),
        pattern_phase=float(rng.uniform(0, 2 * np.pi)),
        cam_offset_mm=tuple(float(v) for v in rng.normal(0, 0.3, 2)),
        cam_tilt_deg=tuple(float(v) for v in rng.normal(0, 1.0, 2)),
        cam_roll_deg=float(rng.normal(0, 3.0)),
    )


def play_operator(u: np.ndarray, width: float, y0: float | None = None) -> np.ndarray:
    """Backlash (play) hysteresis: the output moves only once the input pushes past half the width."""
    half = width / 2
    y = np.empty_like(u, dtype=float)
    prev = float(u[0]) if y0 is None else y0
    for i, ui in enumerate(u):  # sequential by nature; a few thousand samples per session
        prev = min(max(prev, ui - half), ui + half)
        y[i] = prev
    return y


def first_order(u: np.ndarray, dt: float, tau: float, y0: float | None = None) -> np.ndarray:
    """Exact discretisation of dy/dt = (u - y) / tau on a uniform grid."""
    from scipy.signal import lfilter

    a = np.exp(-dt / tau)
    y0 = float(u[0]) if y0 is None else y0
    y, _ = lfilter([1 - a], [1, -a], u, zi=[a * y0])
    return y


def bend_history(servo_deg: np.ndarray, dt: float, build: Build, wear: float) -> np.ndarray:
    """Bend angle (deg) on a uniform time grid, from the servo's present angle on that grid.

    ``wear`` in [0, 1]: a worn finger is softer at the gears (lower gain) and keeps a permanent set.
    """
    u = play_operator(np.asarray(servo_deg, float), build.hysteresis_deg, y0=0.0)
    u = np.clip(u, 0.0, None) / 180.0
    static = build.bend_gain_deg * (1 - 0.08 * wear) * u**build.bend_exponent
    lagged = first_order(static, dt, build.lag_tau_s, y0=0.0)
    creep = build.creep_fraction * first_order(lagged, dt, build.creep_tau_s, y0=0.0)
    permanent_set = 4.0 * wear  # deg: the worn finger no longer comes back straight
    return lagged + creep + permanent_set


def shape(bend_deg, build: Build):
    """Secondary deformation that comes with a bend: (extension fraction, y drift mm, twist deg)."""
    th = np.radians(np.asarray(bend_deg, float))
    full = np.radians(build.bend_gain_deg)
    frac = th / full
    return build.extension_per_rad * th, build.y_drift_mm * frac**2, build.twist_deg * frac


def arc_point(s, bend_rad, arc_len):
    """Centre line point at arc length ``s`` of an arc bent by ``bend_rad`` over ``arc_len`` (x, z)."""
    s = np.asarray(s, float)
    k = np.asarray(bend_rad, float) / arc_len
    small = np.abs(k) < 1e-9
    ks = k * s
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(small, 0.5 * k * s * s, (1 - np.cos(ks)) / np.where(small, 1, k))
        z = np.where(small, s, np.sin(ks) / np.where(small, 1, k))
    return x, z


def tip_pose(bend_deg, build: Build):
    """Tip rigid body pose in frame B for bend angle(s): positions (N, 3) mm and quaternions (N, 4) xyzw."""
    bend_deg = np.atleast_1d(np.asarray(bend_deg, float))
    ext, y_drift, twist = shape(bend_deg, build)
    th = np.radians(bend_deg)
    arc_len = build.length_mm * (1 + ext)
    x, z = arc_point(arc_len, th, arc_len)
    # the rigid tip piece continues along the end tangent; the pivot sits on its top, on the centre line
    x = x + build.tip_offset_mm * np.sin(th)
    z = z + build.tip_offset_mm * np.cos(th)
    pos = np.stack([x, y_drift, z], axis=1)
    rot = Rotation.from_euler("y", th[:, None]) * Rotation.from_euler("z", np.radians(twist)[:, None])
    return pos, rot.as_quat()
