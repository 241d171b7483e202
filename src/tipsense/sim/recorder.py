"""Record one simulated take into a raw session folder, exactly as the rig would (docs/formats.md).

Timeline (host clock): the servo log starts at 0; the cameras start a little later; about a second
after that a flood light shines for about a second (the sync flash); the motion starts after it.
Motion capture runs on its own clock, 0 at its first exported frame, ``mocap_to_host_s`` behind.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ..io.videowrite import VideoWriter
from .kinematics import Build, bend_history
from .loads import Scenario, draw_scenario, simulate as simulate_load
from .mocap import add_noise, draw_base_pose, to_booth, untracked_mask, write_motive_csv
from .render import CameraRenderer, Look
from .render.exposure import READOUT_S, take_shapes
from .shape import N_SEGMENTS, tip_pose_from_strains, tube_frames
from .trajectories import SYNC_SWEEPS, servo_goal, servo_present

FPS = 30.0
MOCAP_HZ = 60.0
SERVO_HZ = 50.0
DT = 0.002  # physics grid, s
CAMERAS = ("cam0", "cam1")
# The takes are recorded with the IMX219's rolling shutter (render.exposure.READOUT_S, 23 ms from the
# first row to the last), and session.json says so (cameras.camN.readout_s), as a lab writes its
# sensor mode's readout: prepare dates each picture and each band of the flash by it (docs/twin.md).
RECORDED_READOUT_S = READOUT_S


@dataclass
class SessionPlan:
    """Everything drawn for one take (written to truth/truth.json)."""

    name: str
    seconds: float
    mocap_to_host_s: float
    cam_start_s: float
    cam1_delay_s: float
    flash_on_s: float
    flash_off_s: float
    motion_start_s: float
    end_s: float
    mocap_end_s: float
    length_units: str
    dropout_rate: float
    gap_rate: float
    gap_length: int
    pos_noise_mm: float
    rot_noise_deg: float
    wear: float
    exposure_s: dict
    look: Look
    scenario: Scenario = Scenario()


def plan_session(name: str, seconds: float, wear: float, look: Look, rng: np.random.Generator,
                 condition: str = "free", build: Build | None = None) -> SessionPlan:
    offset = float(rng.uniform(0.2, 3.0))
    cam_start = float(rng.uniform(0.3, 1.0))
    flash_on = max(cam_start + float(rng.uniform(0.8, 1.3)), offset + float(rng.uniform(0.3, 0.6)))
    flash_off = flash_on + float(rng.uniform(0.8, 1.2))
    end = flash_off + seconds
    motion_start = flash_off + float(rng.uniform(0.4, 1.0))
    scenario = draw_scenario(condition, rng, build or Build("A"), t0=motion_start, t1=end)
    return SessionPlan(
        name=name,
        seconds=seconds,
        mocap_to_host_s=offset,
        cam_start_s=cam_start,
        cam1_delay_s=float(rng.uniform(0.002, 0.008)),
        flash_on_s=flash_on,
        flash_off_s=flash_off,
        motion_start_s=motion_start,
        end_s=end,
        mocap_end_s=end + float(rng.uniform(0.3, 1.0)),
        length_units=str(rng.choice(["Millimeters", "Meters"], p=[0.75, 0.25])),
        dropout_rate=float(rng.uniform(0.002, 0.01)),
        gap_rate=float(rng.uniform(0.0005, 0.002)),
        gap_length=int(rng.integers(4, 16)),
        # Per-axis jitter of a rigid body's pivot: a six-camera Flex 13 booth tracks a static body to
        # a few hundredths to about a tenth of a millimetre (its stated accuracy, 0.2-0.3 mm, also
        # holds calibration error, which moves the whole take and not each sample).
        pos_noise_mm=float(rng.uniform(0.05, 0.12)),
        rot_noise_deg=float(rng.uniform(0.05, 0.2)),
        wear=wear,
        exposure_s={"cam0": look.exposure_s, "cam1": look.exposure_s},
        look=look,
        scenario=scenario,
    )


def _camera_times(plan: SessionPlan, rng: np.random.Generator) -> dict[str, np.ndarray]:
    n = int((plan.end_s - plan.cam_start_s) * FPS)
    base = plan.cam_start_s + np.arange(n) / FPS
    out = {}
    for cam, delay in (("cam0", 0.0), ("cam1", plan.cam1_delay_s)):
        out[cam] = np.round(base + delay + rng.normal(0, 0.0004, n), 6)  # capture jitter, ~0.4 ms
    return out


def _load_columns(scenario: Scenario, strains, force, point, contact) -> dict:
    """Truth columns of the load and the shape: the applied force (N, in B) and where it acts (mm, in B),
    whether an obstacle holds the finger, and each segment's strain (1/mm; tip pose = their kinematics)."""
    cols = {"condition": scenario.condition,
            "fx_n": force[:, 0], "fy_n": force[:, 1], "fz_n": force[:, 2],
            "load_x": point[:, 0], "load_y": point[:, 1], "load_z": point[:, 2],
            "in_contact": (contact & (scenario.condition == "contact")).astype(int)}
    for i in range(N_SEGMENTS):
        for j, axis in enumerate("xyz"):
            cols[f"k{i + 1}{axis}"] = strains[:, i, j]
    return cols


def _tube_columns(strains: np.ndarray, build: Build) -> dict:
    """Truth columns of each tube's top (where its camera sits): position (mm, in B) and orientation
    of tube i's frame there, ``tube{i}_x ... tube{i}_qw`` (tube 0 is cam0's)."""
    R, p, _ = tube_frames(strains, build)
    cols = {}
    for i in range(R.shape[1]):
        q = Rotation.from_matrix(R[:, i, -1]).as_quat()
        for j, axis in enumerate("xyz"):
            cols[f"tube{i}_{axis}"] = p[:, i, -1, j]
        for j, axis in enumerate(("qx", "qy", "qz", "qw")):
            cols[f"tube{i}_{axis}"] = q[:, j]
    return cols


def record_session(folder: Path, plan: SessionPlan, build: Build, size, rng: np.random.Generator, advance=None) -> None:
    """Write ``folder`` (must exist, empty) with cam0/cam1.mp4, mocap.csv, servo.csv, session.json, truth/."""
    folder = Path(folder)
    (folder / "truth").mkdir()
    grid = np.arange(0.0, plan.mocap_end_s + 0.5, DT)
    goal = servo_goal(grid[-1], DT, rng, start_s=plan.motion_start_s, sync_sweeps=SYNC_SWEEPS)[: len(grid)]
    present = servo_present(goal, DT)
    bend = bend_history(present, DT, build, plan.wear)

    motion = simulate_load(plan.scenario, grid, bend, build)  # inertia, creep, friction: once per take

    def shape_at(times):
        """The loaded shape at any host times: (strains, force, point, contact), one row per time.
        Cameras and mocap both read the shape through here, so they see the same finger."""
        return motion.at(times)

    # --- cameras: each frame is drawn from the shapes over its readout and exposure (rolling shutter,
    # motion blur); its truth row is the shape at its timestamp, the start of its first row's exposure
    times = _camera_times(plan, rng)
    look = plan.look
    frames_rows = []
    for cam in CAMERAS:
        t = times[cam]
        e = plan.exposure_s[cam]
        b = np.interp(t, grid, bend)
        sv = np.interp(t, grid, present)
        strains, force, point, contact = shape_at(t)
        shapes = take_shapes(shape_at, lambda x: np.interp(x, grid, present), t, e, build, cam, size[0],
                             readout_s=RECORDED_READOUT_S)
        with CameraRenderer(build, cam, size, look, seed=int(rng.integers(2**31))) as renderer, \
                VideoWriter(folder / f"{cam}.mp4", size[0], size[1], FPS) as vw:
            for k in range(len(t)):
                vw.write(renderer.render(shapes[k], at=t[k], flash_on_off=(plan.flash_on_s, plan.flash_off_s)), t[k])
                if advance:
                    advance(1)
        pos, quat = tip_pose_from_strains(strains, build)
        frames_rows.append(
            pd.DataFrame(
                {"camera": cam, "frame_index": np.arange(len(t)), "t": t,
                 "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
                 "qx": quat[:, 0], "qy": quat[:, 1], "qz": quat[:, 2], "qw": quat[:, 3],
                 "bend_deg": b, "servo_deg": sv, **_load_columns(plan.scenario, strains, force, point, contact),
                 **_tube_columns(strains, build)}
            )
        )
    pd.concat(frames_rows).to_csv(folder / "truth" / "frames.csv", index=False, float_format="%.9g")

    # --- motion capture
    n_m = int((plan.mocap_end_s - plan.mocap_to_host_s) * MOCAP_HZ) + 1
    t_m = np.arange(n_m) / MOCAP_HZ
    t_host = t_m + plan.mocap_to_host_s
    bm = np.interp(t_host, grid, bend)
    strains_m, force_m, point_m, contact_m = shape_at(t_host)
    tip_p, tip_q = tip_pose_from_strains(strains_m, build)
    base_p, base_q = draw_base_pose(rng)
    in_flash = (t_host >= plan.flash_on_s) & (t_host <= plan.flash_off_s)
    # A random occlusion touching the blackout lengthens it, and prepare then (rightly) refuses the
    # take as a flash whose length disagrees between the streams. A lab starts a take with the
    # finger in clear view, so the twin keeps random gaps 0.25 s away from the flash.
    near_flash = (t_host >= plan.flash_on_s - 0.25) & (t_host <= plan.flash_off_s + 0.25)
    bodies, tracked = {}, {}
    for name in ("tip", "base"):
        if name == "tip":
            p, q = to_booth(base_p, base_q, tip_p, tip_q)
        else:
            p, q = np.tile(base_p, (n_m, 1)), np.tile(base_q, (n_m, 1))
        p, q = add_noise(p, q, rng, pos_sigma_mm=plan.pos_noise_mm, rot_sigma_deg=plan.rot_noise_deg)
        lost = untracked_mask(n_m, rng, dropout_rate=plan.dropout_rate, gap_rate=plan.gap_rate, gap_length=plan.gap_length)
        tracked[name] = ~((lost & ~near_flash) | in_flash)
        err = rng.uniform(0.08, 0.25) * (1 + 0.2 * rng.standard_normal(n_m)) ** 2
        bodies[name] = (p, q, err, tracked[name])
    start = f"2024-{rng.integers(1, 13):02d}-{rng.integers(1, 29):02d} {rng.integers(1, 13):02d}.{rng.integers(0, 60):02d}.{rng.integers(0, 60):02d}.{rng.integers(0, 1000):03d} {rng.choice(['AM', 'PM'])}"
    write_motive_csv(folder / "mocap.csv", rate_hz=MOCAP_HZ, bodies=bodies, units=plan.length_units,
                     take_name=f"Take {plan.name}", start_time=start, rng=rng)
    pd.DataFrame(
        {"frame": np.arange(n_m), "t": t_m,
         "x": tip_p[:, 0], "y": tip_p[:, 1], "z": tip_p[:, 2],
         "qx": tip_q[:, 0], "qy": tip_q[:, 1], "qz": tip_q[:, 2], "qw": tip_q[:, 3],
         **{f"base_{k}": np.full(n_m, v) for k, v in zip(("x", "y", "z"), base_p)},
         **{f"base_{k}": np.full(n_m, v) for k, v in zip(("qx", "qy", "qz", "qw"), base_q)},
         "tip_tracked": tracked["tip"].astype(int), "base_tracked": tracked["base"].astype(int),
         "bend_deg": bm, **_load_columns(plan.scenario, strains_m, force_m, point_m, contact_m)}
    ).to_csv(folder / "truth" / "mocap.csv", index=False, float_format="%.9g")

    # --- servo log (host clock, ~50 Hz with scheduling jitter)
    n_s = int(grid[-1] * SERVO_HZ)
    t_s = np.sort(np.arange(n_s) / SERVO_HZ + rng.uniform(0, 0.002, n_s))
    idx = np.clip(np.searchsorted(grid, t_s), 1, len(grid) - 1)
    idx -= (t_s - grid[idx - 1]) < (grid[idx] - t_s)  # the nearest physics sample, not the next one
    pd.DataFrame({"t": t_s, "goal_deg": goal[idx], "present_deg": present[idx]}).to_csv(
        folder / "servo.csv", index=False, float_format="%.4f"
    )

    # --- session description (nothing here reveals the truth)
    session = {
        "schema": "tipsense.session/1",
        "cameras": {cam: {"video": f"{cam}.mp4", "exposure_s": plan.exposure_s[cam], "readout_s": RECORDED_READOUT_S}
                    for cam in CAMERAS},
        "mocap": {"file": "mocap.csv", "tip": "tip", "base": "base"},
        "servo": "servo.csv",
        "finger": {"build": build.name, "marker": bool(look.marker)},
        "condition": plan.scenario.condition,  # as a lab notes it: free, contact, payload or push
        "notes": "",
    }
    (folder / "session.json").write_text(json.dumps(session, indent=2) + "\n", encoding="utf-8")
    plan_dict = {k: v for k, v in plan.__dict__.items() if k not in ("look", "scenario")}
    truth = {
        "schema": "tipsense.truth/1",
        "mocap_to_host_s": plan.mocap_to_host_s,
        "flash": {"on_host_s": plan.flash_on_s, "off_host_s": plan.flash_off_s},
        "base_pose": {"p": base_p.tolist(), "q": base_q.tolist()},
        "build": build.to_dict(),
        "session": {**plan_dict, "look": look.to_dict()},
        "scenario": plan.scenario.to_dict(),
    }
    (folder / "truth" / "truth.json").write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
