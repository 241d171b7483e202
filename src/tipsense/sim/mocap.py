"""Motion capture as the booth sees it: rigid bodies in the booth frame with noise, dropouts, gaps
and the blackout during the sync flash, written as a Motive CSV export (format 1.23 layout).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

MOTIVE_COLUMNS = ["X", "Y", "Z", "W", "X", "Y", "Z", ""]  # rotation xyzw, position xyz, mean marker error


def draw_base_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Booth pose of base frame B: Motive is y-up, the finger stands on a table ~800 mm up."""
    up = Rotation.from_euler("x", -90, degrees=True)  # B's +z (finger axis) -> booth +y
    yaw = Rotation.from_euler("y", rng.uniform(-180, 180), degrees=True)
    tilt = Rotation.from_rotvec(np.radians(rng.normal(0, 1.0, 3)))
    q = (yaw * up * tilt).as_quat()
    p = np.array([rng.uniform(-600, 600), rng.uniform(760, 860), rng.uniform(-600, 600)])
    return p, q


def to_booth(base_p, base_q, pos_b, quat_b):
    """Compose the booth pose of B with poses expressed in B."""
    rb = Rotation.from_quat(base_q)
    return base_p + rb.apply(pos_b), (rb * Rotation.from_quat(quat_b)).as_quat()


def untracked_mask(n: int, rng: np.random.Generator, *, dropout_rate: float, gap_rate: float, gap_length: int) -> np.ndarray:
    """Which of ``n`` samples one rigid body loses: isolated single-sample dropouts (probability
    ``dropout_rate`` per sample) plus longer gaps starting with probability ``gap_rate`` per sample and
    lasting ``gap_length`` samples on average (uniform in gap_length +- a third, at least 2)."""
    drop = rng.random(n) < dropout_rate
    starts = np.flatnonzero(rng.random(n) < gap_rate)
    spread = max(1, gap_length // 3)
    lo = max(2, gap_length - spread)
    lengths = rng.integers(lo, lo + 2 * spread + 1, len(starts))
    lost = np.zeros(n, bool)
    for s, length in zip(starts, lengths):
        lost[s : s + length] = True
    # a dropout is one lost sample between tracked ones; neighbours of a gap or of another dropout
    # would merge into a longer gap, so they are not drawn as dropouts
    near = np.zeros(n + 2, bool)
    near[:-2] |= lost | drop
    near[2:] |= lost | drop
    drop &= ~near[1:-1] & ~lost
    lost |= drop
    return lost


def add_noise(pos, quat, rng: np.random.Generator, *, pos_sigma_mm: float, rot_sigma_deg: float):
    """Submillimetre position jitter and a little orientation jitter, as a well-calibrated booth gives."""
    pos = pos + rng.normal(0, pos_sigma_mm, pos.shape)
    q = (Rotation.from_rotvec(np.radians(rng.normal(0, rot_sigma_deg, pos.shape))) * Rotation.from_quat(quat)).as_quat()
    q *= np.sign(q[:, 3:4] + 1e-12)  # Motive reports w >= 0 most of the time; keep one hemisphere
    return pos, q


def _hex_id(rng: np.random.Generator) -> str:
    return "".join(f"{v:02X}" for v in rng.integers(0, 256, 16))


def write_motive_csv(
    path,
    *,
    rate_hz: float,
    bodies: dict,
    units: str,
    take_name: str,
    start_time: str,
    rng: np.random.Generator,
) -> None:
    """Write a Motive 1.23 CSV export of rigid bodies.

    ``bodies``: name -> (pos (N,3) mm booth, quat (N,4) xyzw, marker_error (N,) mm, tracked (N,) bool).
    Lengths are written in ``units`` ("Millimeters" or "Meters"); untracked samples are empty cells.
    Lines end in CRLF as Motive writes them.
    """
    scale = {"Millimeters": 1.0, "Meters": 1e-3}[units]
    n = len(next(iter(bodies.values()))[0])
    meta = [
        "Format Version", "1.23", "Take Name", take_name, "Take Notes", "",
        "Capture Frame Rate", f"{rate_hz:.6f}", "Export Frame Rate", f"{rate_hz:.6f}",
        "Capture Start Time", start_time, "Total Frames in Take", str(n), "Total Exported Frames", str(n),
        "Rotation Type", "Quaternion", "Length Units", units, "Coordinate Space", "Global",
    ]
    names = list(bodies)
    ids = {name: f'"{_hex_id(rng)}"' for name in names}
    rows = [",".join(meta), ""]
    rows.append(",Type," + ",".join("Rigid Body" for _ in names for _ in range(8)))
    rows.append(",Name," + ",".join(name for name in names for _ in range(8)))
    rows.append(",ID," + ",".join(ids[name] for name in names for _ in range(8)))
    kinds = ["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]
    rows.append(",," + ",".join(k for _ in names for k in kinds))
    rows.append("Frame,Time (Seconds)," + ",".join(c for _ in names for c in MOTIVE_COLUMNS))

    cells = []
    for name in names:
        pos, quat, err, tracked = bodies[name]
        block = np.column_stack([quat, pos * scale, err * scale])
        text = np.char.mod("%.6f", block)
        text[~np.asarray(tracked, bool)] = ""
        cells.append(text)
    table = np.concatenate(cells, axis=1)
    frames = np.arange(n)
    times = np.char.mod("%.6f", frames / rate_hz)
    for i in range(n):
        rows.append(f"{i},{times[i]}," + ",".join(table[i]))
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write("\r\n".join(rows) + "\r\n")
