"""What pushes back on the finger during a take: its condition (scenario) and the load it applies.

``free``: nothing (the finger bends where its servo sends it). ``contact``: a rigid flat object in
the finger's path; once the servo has bent the finger onto it, it stops the tip (``stop``) or the
middle of the finger, around which the outer segment keeps bending (``wrap``), while the servo keeps
turning. ``payload``: a mass hung at the tip for the whole take. ``push``: brief hand-like pushes
at the tip, across the bending plane and in it. A scenario is drawn once per take; ``apply`` turns
the servo's rest shape at any instants into the loaded shape and the load at those instants.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import TipsenseError
from .shape import N_SEGMENTS, forward_kinematics, load_point, rest_strains, solve_contact, solve_statics

CONDITIONS = ("free", "contact", "payload", "push")
GRAVITY = 9.81e-3  # N per gram
UP_B = np.array([0.0, 0.0, 1.0])  # the finger stands upright: +z of B points up (see mocap.draw_base_pose)


@dataclass(frozen=True)
class Scenario:
    """One take's load programme (written to truth/truth.json)."""

    condition: str = "free"
    # contact: obstacle surface normal (unit, B; pointing into the object) and depth, the finger point
    # it stops (node: 1 = end of the first segment, N_SEGMENTS = tip pivot) and that point's offset
    contact_kind: str = ""
    contact_bend_deg: float = 0.0  # rest bend at which the free finger would first touch it
    normal: tuple = (1.0, 0.0, 0.0)
    depth_mm: float = 0.0
    node: int = N_SEGMENTS
    offset_mm: tuple = (0.0, 0.0, 0.0)  # in the node's frame; a y offset puts the load on one tube
    payload_g: float = 0.0
    # push: one row per push: start s, duration s, force (fx, fy, fz) N in B at the tip (+offset)
    pushes: tuple = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return asdict(self)


def parse_conditions(text: str) -> tuple[str, ...]:
    """``"free,contact"`` -> ("free", "contact"); a clear error for an unknown or empty list."""
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    bad = [c for c in names if c not in CONDITIONS]
    if bad or not names:
        raise TipsenseError(f"--conditions {text!r}: expected a comma-separated list of {', '.join(CONDITIONS)}")
    return names


def draw_scenario(condition: str, rng: np.random.Generator, build, *, t0: float, t1: float) -> Scenario:
    """Draw ``condition``'s load for a take whose motion runs from host time ``t0`` to ``t1``."""
    if condition == "free":
        return Scenario()
    if condition == "contact":
        kind = "stop" if rng.random() < 0.6 else "wrap"
        node = N_SEGMENTS if kind == "stop" else 1
        bend = float(rng.uniform(15.0, 40.0) if kind == "stop" else rng.uniform(25.0, 50.0))
        # a slanted surface pushes the finger out of its plane; it touches one tube more than the other
        tilt_y, tilt_z = rng.uniform(-0.35, 0.35), rng.uniform(-0.3, 0.3)
        n = np.array([1.0, tilt_y, tilt_z])
        n /= np.linalg.norm(n)
        offset = np.array([0.0, rng.uniform(-0.5, 0.5) * build.spacing_mm, 0.0])
        fk = forward_kinematics(rest_strains([bend], build), build)
        depth = float((load_point(fk, np.array([node]), offset) @ n)[0])
        return Scenario(condition, kind, bend, tuple(n), depth, node, tuple(offset))
    if condition == "payload":
        offset = (float(rng.uniform(-6, 6)), float(rng.uniform(-10, 10)), float(rng.uniform(0, 8)))
        return Scenario(condition, payload_g=float(rng.uniform(60.0, 200.0)), offset_mm=offset)
    if condition == "push":
        pushes, t = [], t0 + float(rng.uniform(0.3, 1.5))
        while t < t1:
            dur = float(rng.uniform(0.3, 1.5))
            az = rng.uniform(0, 2 * np.pi)  # across the bending plane and in it
            mag = rng.uniform(1.5, 3.5)
            f = (mag * np.cos(az), mag * np.sin(az), float(rng.normal(0, 0.2)))
            pushes.append((t, dur, *(float(v) for v in f)))
            t += dur + float(rng.uniform(0.2, 1.2))
        offset = (0.0, float(rng.uniform(-0.4, 0.4) * build.spacing_mm), 0.0)
        return Scenario(condition, pushes=tuple(pushes), offset_mm=offset)
    raise TipsenseError(f"unknown condition {condition!r}")


def push_force(t: np.ndarray, pushes) -> np.ndarray:
    """(N, 3) N: each push rises and falls as a raised cosine over its duration."""
    f = np.zeros((len(t), 3))
    for start, dur, fx, fy, fz in pushes:
        ph = np.clip((t - start) / dur, 0, 1)
        env = np.where((ph > 0) & (ph < 1), 0.5 - 0.5 * np.cos(2 * np.pi * ph), 0.0)
        f += env[:, None] * np.array([fx, fy, fz])
    return f


def apply(scenario: Scenario, t: np.ndarray, bend_deg: np.ndarray, build):
    """Loaded strains (N, S, 3) and the load (force (N, 3) N in B, point (N, 3) mm in B, in contact
    (N,) bool) at instants ``t`` where the servo's rest bend is ``bend_deg``."""
    rest = rest_strains(bend_deg, build)
    n = len(rest)
    offset = np.asarray(scenario.offset_mm, float)
    node = np.full(n, scenario.node)
    if scenario.condition == "contact":
        strains, force = solve_contact(rest, build, normal=scenario.normal, depth=scenario.depth_mm,
                                       node=scenario.node, offset=offset)
    elif scenario.condition == "payload":
        force = np.tile(-UP_B * scenario.payload_g * GRAVITY, (n, 1))
        strains = solve_statics(rest, force, build, node=node, offset=offset)
    elif scenario.condition == "push":
        force = push_force(np.asarray(t, float), scenario.pushes)
        strains = solve_statics(rest, force, build, node=node, offset=offset)
    else:
        strains, force = rest, np.zeros((n, 3))
    point = load_point(forward_kinematics(strains, build), node, offset)
    return strains, force, point, np.linalg.norm(force, axis=1) > 0
