"""Finger geometry and bending physics: from a servo-angle history to the tip pose in base frame B.

The servo sets the finger's rest bend (its shape and the loads on it are in shape.py and loads.py).
What makes the servo angle alone insufficient even for the free finger, as in real HSAs, is
modelled explicitly: a play (backlash) hysteresis operator, a first-order
viscoelastic lag, slow creep over the session and a permanent set that grows with wear.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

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
    hysteresis_deg: float = 1.5  # play width on the servo angle (loading vs unloading)
    lag_tau_s: float = 0.1  # viscoelastic time constant of curvature following the servo
    creep_fraction: float = 0.04  # extra bend after holding a load for long (relative)
    creep_tau_s: float = 75.0
    extension_per_rad: float = 0.02  # axial extension (relative) per radian of bend
    y_drift_mm: float = 1.2  # out-of-plane tip drift at full bend (sign: build-specific)
    twist_deg: float = 2.5  # tip twist about z at full bend
    pattern_phase: float = 0.0  # angular phase of the auxetic lattice, rad
    # each camera is glued into the top piece on its own, so each has its own mounting (cam0's, cam1's)
    cam_offset_mm: tuple = (0.0, 0.0)  # cam0's position offset in its tube's cross-section (x, y)
    cam_tilt_deg: tuple = (0.0, 0.0)  # cam0's tilt about its x and y axes
    cam_roll_deg: float = 0.0  # cam0's roll about its optical axis
    cam1_offset_mm: tuple = (0.0, 0.0)
    cam1_tilt_deg: tuple = (0.0, 0.0)
    cam1_roll_deg: float = 0.0
    # stiffness of the pair of tubes (see shape.py): in-plane bending, out-of-plane / in-plane, torsion.
    # 3e4 N mm^2 puts a 1 N tip force about 11 mm away on the straight finger, as soft HSA fingers do.
    bend_stiffness_nmm2: float = 3.2e4
    lateral_stiffness_ratio: float = 2.8  # the two tubes side by side resist bending toward +-y more
    torsion_stiffness_nmm2: float = 1.2e4
    # inertia and damping (dynamics.py; the reasoning is in docs/twin.md): the two printed tubes
    # together, the top piece with both cameras and LED boards, the modal damping ratio
    tube_mass_g: float = 24.0
    tip_mass_g: float = 25.0
    damping_ratio: float = 0.08

    @property
    def inner_radius_mm(self) -> float:
        return self.outer_radius_mm - self.wall_mm

    def mount(self, cam: str) -> tuple[tuple, tuple, float]:
        """``cam``'s (offset mm (x, y), tilt deg (about x, y), roll deg) in its tube."""
        if cam == "cam1":
            return self.cam1_offset_mm, self.cam1_tilt_deg, self.cam1_roll_deg
        return self.cam_offset_mm, self.cam_tilt_deg, self.cam_roll_deg

    def to_dict(self) -> dict:
        return asdict(self)


def draw_build(rng: np.random.Generator, name: str) -> Build:
    """A finger build: printing and assembly differ slightly from one finger to the next."""
    build = Build(
        name=name,
        outer_radius_mm=float(rng.uniform(12.6, 13.0)),
        wall_mm=float(rng.uniform(2.2, 2.6)),
        spacing_mm=float(rng.uniform(26.5, 27.5)),
        tip_offset_mm=float(rng.uniform(10.0, 14.0)),
        bend_gain_deg=float(rng.uniform(60.0, 80.0)),
        bend_exponent=float(rng.uniform(1.05, 1.3)),
        # centred on the fit to the real HSA platform (docs/twin.md, scripts/fit_twin.py): hysteresis
        # 0-1.7 deg, lag and dead time below what the ~0.1 s logs resolve, creep up to 6 % over ~60-90 s
        hysteresis_deg=float(rng.uniform(0.5, 2.5)),
        lag_tau_s=float(rng.uniform(0.05, 0.15)),
        creep_fraction=float(rng.uniform(0.01, 0.06)),
        creep_tau_s=float(rng.uniform(50.0, 100.0)),
        extension_per_rad=float(rng.uniform(0.01, 0.03)),
        y_drift_mm=float(rng.choice([-1, 1]) * rng.uniform(0.5, 2.0)),
        twist_deg=float(rng.choice([-1, 1]) * rng.uniform(1.0, 4.0)),
        pattern_phase=float(rng.uniform(0, 2 * np.pi)),
        cam_offset_mm=tuple(float(v) for v in rng.normal(0, 0.3, 2)),
        cam_tilt_deg=tuple(float(v) for v in rng.normal(0, 1.0, 2)),
        cam_roll_deg=float(rng.normal(0, 3.0)),
        bend_stiffness_nmm2=float(rng.uniform(2.5e4, 4.0e4)),
        lateral_stiffness_ratio=float(rng.uniform(2.2, 3.5)),
        torsion_stiffness_nmm2=float(rng.uniform(0.9e4, 1.6e4)),
    )
    # the inertia and damping, and cam1's mounting, come from the build's own draws, not from rng, so
    # that adding them moved no other draw of a study (the same seed gives the same fingers, takes
    # and timing; cam0 keeps the mounting it had)
    own = own_generator(build.bend_gain_deg, build.pattern_phase, build.torsion_stiffness_nmm2)
    build = replace(build, tube_mass_g=float(own.uniform(20.0, 28.0)), tip_mass_g=float(own.uniform(20.0, 30.0)),
                    damping_ratio=float(own.uniform(0.05, 0.12)))
    own = own_generator(build.cam_roll_deg, *build.cam_offset_mm, *build.cam_tilt_deg)
    return replace(build, cam1_offset_mm=tuple(float(v) for v in own.normal(0, 0.3, 2)),
                   cam1_tilt_deg=tuple(float(v) for v in own.normal(0, 1.0, 2)), cam1_roll_deg=float(own.normal(0, 3.0)))


def own_generator(*values: float) -> np.random.Generator:
    """A generator seeded by the bits of already drawn numbers: later additions to a draw that must
    not move the draws after it."""
    return np.random.default_rng(np.asarray(values, np.float64).view(np.uint64).tolist())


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


def tip_pose(bend_deg, build: Build):
    """Tip rigid body pose in frame B of the unloaded finger at bend angle(s): positions (N, 3) mm and
    quaternions (N, 4) xyzw, the forward kinematics of its rest shape (shape.py)."""
    from .shape import rest_strains, tip_pose_from_strains

    return tip_pose_from_strains(rest_strains(bend_deg, build), build)
