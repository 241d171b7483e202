"""Read OptiTrack Motive CSV exports (format versions 1.21-1.25) into per-body tables in mm.

An export without a Length Units row keeps the file's own numbers (``meta["length_units"]`` is
None) until the caller knows the unit and calls ``apply_length_units``; nothing assumes metres.

The header rows (metadata, Type, Name, ID, optional Parent, data kind, column names) are parsed
with the csv module; the data block goes through pandas' C parser so a 10-minute take reads fast.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from .text import decode_text

UNIT_TO_MM = {"meters": 1000.0, "centimeters": 10.0, "millimeters": 1.0}
EULER_ORDERS = {"XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"}
# Beyond these a value is a corrupt export, not a pose in a lab (mm; quaternion norm).
MAX_ABS_POSITION_MM = 100_000.0
QUAT_NORM_TOL = 0.01

_META_KEYS = {
    "Format Version": "format_version",
    "Take Name": "take_name",
    "Take Notes": "take_notes",
    "Capture Frame Rate": "capture_rate_hz",
    "Export Frame Rate": "export_rate_hz",
    "Capture Start Time": "capture_start_time",
    "Capture Start Frame": "capture_start_frame",
    "Total Frames in Take": "total_frames_in_take",
    "Total Exported Frames": "total_exported_frames",
    "Rotation Type": "rotation_type",
    "Length Units": "length_units",
    "Coordinate Space": "coordinate_space",
}
_FLOAT_META = {"capture_rate_hz", "export_rate_hz"}
_INT_META = {"total_frames_in_take", "total_exported_frames", "capture_start_frame"}
_KIND = {"rigid body": "rigid_bodies", "rigid body marker": "rigid_body_markers", "marker": "markers"}


@dataclass
class MotiveTake:
    """One Motive export: metadata and one DataFrame per rigid body / rigid body marker / marker.

    Every table has ``frame, t, t_file, x, y, z`` (mm; NaN where untracked); rigid bodies add
    ``qx, qy, qz, qw``; ``mean_marker_error`` (mm) and ``marker_quality`` appear when exported.
    ``t`` is frame / export rate (s); ``t_file`` is the file's own Time column. When the export
    has no Length Units row, lengths are the file's own numbers and ``meta["position_units"]`` is
    "file" instead of "mm".
    """

    path: Path
    meta: dict
    rigid_bodies: dict[str, pd.DataFrame] = field(default_factory=dict)
    rigid_body_markers: dict[str, pd.DataFrame] = field(default_factory=dict)
    markers: dict[str, pd.DataFrame] = field(default_factory=dict)
    other: dict[str, dict[str, pd.DataFrame]] = field(default_factory=dict)  # skeleton bones etc.
    timecode: pd.Series | None = None

    @property
    def n_frames(self) -> int:
        return int(self.meta["frames"])

    def body(self, name: str) -> pd.DataFrame:
        """The rigid body called ``name``; InputError listing the available ones when absent."""
        if name not in self.rigid_bodies:
            have = ", ".join(repr(n) for n in self.rigid_bodies) or "none"
            raise InputError(self.path, f"no rigid body named {name!r} (rigid bodies in this take: {have})")
        return self.rigid_bodies[name]


def _num(text: str, cast):
    try:
        return cast(float(text))
    except (TypeError, ValueError):
        return None


def _parse_meta(cells: list[str]) -> dict:
    raw = {}
    for i in range(0, len(cells) - 1, 2):
        key = cells[i].strip()
        if key:
            raw[key] = cells[i + 1]
    meta: dict = {"extra": {}}
    for key, value in raw.items():
        name = _META_KEYS.get(key)
        if name is None:
            meta["extra"][key] = value
        elif name in _FLOAT_META:
            meta[name] = _num(value, float)
        elif name in _INT_META:
            meta[name] = _num(value, int)
        elif name == "capture_start_time":
            meta[name] = value  # locale AM/PM markers ("PM", "DU.", "") vary: keep it verbatim
        else:
            meta[name] = value.strip()
    return meta


def _rows(lines: list[str]) -> list[list[str]]:
    return [[c.strip() for c in r] for r in csv.reader(lines)]


def _cell_counts(lines: list[str]) -> np.ndarray:
    """Cells on each line (every quote closed on its own line: see read_motive)."""
    if any('"' in ln for ln in lines):  # quoted fields may hold commas: let csv count them
        return np.fromiter((len(r) for r in csv.reader(lines)), dtype=np.int64, count=len(lines))
    return np.fromiter((ln.count(",") + 1 for ln in lines), dtype=np.int64, count=len(lines))


def _refuse_unclosed_quote(path: Path, lines: list[str], first_line: int) -> None:
    """InputError at the first of ``lines`` (file line ``first_line`` onwards) whose quotes do not
    pair up (a quote inside a quoted cell is doubled). Such a quote would run the cell on into the
    lines below it: every line after it read as one cell of this row."""
    i = next((i for i, ln in enumerate(lines) if '"' in ln and ln.count('"') % 2), None)
    if i is not None:
        raise InputError(path, "a quote opens a cell that does not end on its row", line=first_line + i)


def read_motive(path: str | Path) -> MotiveTake:
    """Read a Motive CSV export; see MotiveTake. Bad input raises InputError with file and line."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read Motive CSV: {e.strerror or e}") from None
    text = decode_text(raw)
    if "\x00" in text:
        raise InputError(path, "holds NUL bytes: not a text Motive CSV export (damaged, or UTF-16 without a byte-order mark)")
    lines = text.splitlines()  # CRLF, LF and CR alike
    if not lines:
        raise InputError(path, "empty file, not a Motive CSV export", line=1)

    first = _rows(lines[:1])[0] if lines[0].strip() else []
    if not first or first[0] != "Format Version":
        raise InputError(path, "not a Motive CSV export (the first row must start with 'Format Version')", line=1)
    meta = _parse_meta(first)

    # Locate the column-name row ("Frame, Time (Seconds)[, TimeCode], X, Y, ...").
    header_at = None
    for i in range(1, min(len(lines), 20)):
        cells = _rows(lines[i : i + 1])
        if cells and cells[0] and "Frame" in cells[0][:3]:
            header_at = i
            break
    if header_at is None:
        raise InputError(path, "no 'Frame,Time' column header row in the first 20 lines; not a Motive CSV export")
    _refuse_unclosed_quote(path, lines[: header_at + 1], 1)
    head_rows = _rows(lines[1 : header_at + 1])
    colnames = head_rows[-1]
    labelled = {}  # Type / Name / ID / Parent rows, by their label cell
    unlabelled = []
    for r in head_rows[:-1]:
        if not any(r):
            continue
        label = next((c for c in r[:4] if c), "")
        if label in ("Type", "Name", "ID", "Parent"):
            labelled[label] = r
        else:
            unlabelled.append(r)
    # The data-kind row (Rotation / Position / ...) never has a label. Old exports left the
    # others unlabelled too (",,Rigid Body,..."): then they come in the order Type, Name, ID, Parent.
    kind_row = unlabelled.pop() if unlabelled else None
    for label in ("Type", "Name", "ID", "Parent"):
        if label not in labelled and unlabelled:
            labelled[label] = unlabelled.pop(0)
    if "Type" not in labelled or "Name" not in labelled or kind_row is None:
        raise InputError(path, "Motive header incomplete: need the Type, Name and data-kind rows above 'Frame'", line=header_at + 1)

    type_row, name_row = labelled["Type"], labelled["Name"]
    type_label_at = type_row.index("Type") if "Type" in type_row[:4] else 1
    width = max(len(colnames), len(type_row), len(name_row), len(kind_row))

    def cell(row, j):
        return row[j] if j < len(row) else ""

    data_cols = [j for j in range(type_label_at + 1, width) if cell(type_row, j)]
    if not data_cols:
        raise InputError(path, "no rigid body or marker columns in the header", line=header_at)
    first_data = data_cols[0]
    n_cols = data_cols[-1] + 1  # trailing empty columns (spreadsheet re-saves) are not data
    prefix = [cell(colnames, j).lower() for j in range(first_data)]
    frame_col = 0
    time_col = next((j for j, c in enumerate(prefix) if c.startswith("time") and "code" not in c), None)
    tc_col = next((j for j, c in enumerate(prefix) if "timecode" in c.replace(" ", "")), None)

    rot_type = meta.get("rotation_type") or _rotation_type_from_columns(type_row, kind_row, colnames, data_cols, cell)
    meta["rotation_type_assumed"] = not meta.get("rotation_type")
    meta["rotation_type"] = rot_type
    euler = rot_type.upper() in EULER_ORDERS
    if not euler and rot_type.lower() != "quaternion":
        raise InputError(path, f"unknown Rotation Type {rot_type!r} (expected Quaternion or XYZ, ZYX, ...)", line=1)
    # Without a Length Units row the unit is unknown (older exports and re-saved files lack it):
    # keep the file's numbers and let the caller decide (tipsense.io.units), never assume one.
    units = meta.get("length_units") or None
    meta["length_units"] = units
    if units is not None and units.lower() not in UNIT_TO_MM:
        raise InputError(path, f"unknown Length Units {units!r} (expected Meters, Centimeters or Millimeters)", line=1)
    scale = 1.0 if units is None else UNIT_TO_MM[units.lower()]
    meta["position_units"] = "file" if units is None else "mm"

    # The data block: drop all-empty trailing rows (spreadsheets leave them), then check widths.
    data_lines = lines[header_at + 1 :]
    while data_lines and not data_lines[-1].replace(",", "").replace('"', "").strip():
        data_lines.pop()
    line0 = header_at + 2  # 1-based file line of data_lines[0]
    if not data_lines:
        raise InputError(path, "header only: the export holds no data rows", line=header_at + 1)
    _refuse_unclosed_quote(path, data_lines, line0)
    counts = _cell_counts(data_lines)
    short = np.flatnonzero(counts < n_cols)
    if short.size:
        i = int(short[0])
        raise InputError(path, f"row has {counts[i]} cells, the header defines {n_cols}", line=line0 + i)
    maxw = int(counts.max())
    try:
        df = pd.read_csv(
            io.StringIO("\n".join(data_lines)),
            header=None,
            names=range(maxw),
            skip_blank_lines=False,
            keep_default_na=False,
            na_values=[""],
            dtype={j: str for j in ([tc_col] if tc_col is not None else [])},
            engine="c",
            low_memory=False,
        )
    except (pd.errors.ParserError, ValueError) as e:
        raise InputError(path, f"cannot parse the data rows: {e}", line=line0) from None

    # Spreadsheet re-saves pad rows with empty cells; anything non-empty there is a broken row.
    if maxw > n_cols:
        extra = df.iloc[:, n_cols:].notna().any(axis=1).to_numpy()
        if extra.any():
            i = int(np.flatnonzero(extra)[0])
            raise InputError(path, f"row has {counts[i]} cells, the header defines {n_cols}", line=line0 + i)

    numeric_cols = [frame_col] + ([time_col] if time_col is not None else []) + data_cols
    values = np.empty((len(df), n_cols), dtype=np.float64)
    for j in numeric_cols:
        col = df[j]
        if col.dtype.kind in "fiu":
            values[:, j] = col.to_numpy(dtype=np.float64)
            continue
        num = pd.to_numeric(col, errors="coerce")
        bad = num.isna() & col.notna()
        # pandas reads "nan"/"inf" text as numbers; a Motive export never writes them.
        low = col.astype(str).str.strip().str.lower()
        bad |= low.isin(["nan", "-nan", "inf", "-inf", "+inf", "infinity", "-infinity"])
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise InputError(path, f"non-numeric value {col.iloc[i]!r} in column '{_colname(name_row, colnames, kind_row, j)}'", line=line0 + i, column=j + 1)
        values[:, j] = num.to_numpy(dtype=np.float64)
    blank_rows = np.all(np.isnan(values[:, numeric_cols]), axis=1)
    if blank_rows.any():
        i = int(np.flatnonzero(blank_rows)[0])
        raise InputError(path, "empty row inside the data block", line=line0 + i)

    frames = values[:, frame_col]
    if np.isnan(frames).any():
        i = int(np.flatnonzero(np.isnan(frames))[0])
        raise InputError(path, "missing frame number", line=line0 + i, column=frame_col + 1)
    not_whole = ~np.isfinite(frames) | (frames != np.round(frames))  # inf rounds to itself
    if not_whole.any():
        i = int(np.flatnonzero(not_whole)[0])
        raise InputError(path, f"frame number {float(frames[i])!r} is not an integer", line=line0 + i, column=frame_col + 1)
    step = np.diff(frames)
    if np.any(step <= 0):
        i = int(np.flatnonzero(step <= 0)[0]) + 1
        raise InputError(path, f"frame numbers not increasing ({int(frames[i - 1])} then {int(frames[i])})", line=line0 + i, column=frame_col + 1)
    t_file = values[:, time_col] if time_col is not None else np.full(len(frames), np.nan)
    if time_col is not None:
        if np.isnan(t_file).any():
            i = int(np.flatnonzero(np.isnan(t_file))[0])
            raise InputError(path, "missing time", line=line0 + i, column=time_col + 1)
        if np.any(np.diff(t_file) < 0):
            i = int(np.flatnonzero(np.diff(t_file) < 0)[0]) + 1
            raise InputError(path, f"time goes backwards ({t_file[i - 1]} then {t_file[i]} s)", line=line0 + i, column=time_col + 1)
    inf = ~np.isfinite(values[:, data_cols]) & ~np.isnan(values[:, data_cols])
    if inf.any():
        i, k = (int(v) for v in np.argwhere(inf)[0])
        j = data_cols[k]
        raise InputError(path, f"infinite value in column '{_colname(name_row, colnames, kind_row, j)}'", line=line0 + i, column=j + 1)

    rate = meta.get("export_rate_hz") or meta.get("capture_rate_hz")
    if not rate or rate <= 0:
        raise InputError(path, "no usable Export Frame Rate in the metadata row", line=1)
    meta["export_rate_hz"] = float(rate)
    # Frame numbers normally count export frames; some exports at a reduced rate keep the
    # capture frame numbers instead. The file's Time column tells which one this file does.
    cap = meta.get("capture_rate_hz")
    if time_col is not None and cap and cap != rate and len(frames) > 1:
        if np.median(np.abs(t_file - frames / cap)) < np.median(np.abs(t_file - frames / rate)):
            rate = float(cap)
    meta["frame_rate_for_t_hz"] = float(rate)
    t = frames / rate

    take = MotiveTake(path=path, meta=meta)
    if tc_col is not None:
        take.timecode = df[tc_col].astype(str)

    # Group columns into (type, name) bodies in header order.
    groups: dict[tuple[str, str], list[int]] = {}
    for j in data_cols:
        groups.setdefault((cell(type_row, j), cell(name_row, j)), []).append(j)
    frame_int = frames.astype(np.int64)
    for (kind, name), cols in groups.items():
        table = {"frame": frame_int, "t": t, "t_file": t_file}
        rot = {}
        for j in cols:
            what, axis = cell(kind_row, j).lower(), cell(colnames, j).lower()
            v = values[:, j]
            if what == "position" and axis in ("x", "y", "z"):
                table[axis] = v * scale
            elif what == "rotation" and axis in ("x", "y", "z", "w"):
                rot[axis] = v
            elif what == "mean marker error":
                table["mean_marker_error"] = v * scale
            elif what == "marker quality":
                table["marker_quality"] = v
            else:
                table[f"{what}_{axis}".strip("_").replace(" ", "_")] = v
        bucket = _KIND.get(kind.lower())
        _require_columns(path, kind, name, bucket, table, rot, header_at + 1, cols[0] + 1)
        if rot:
            table.update(_quaternion(path, rot, euler, rot_type, cols, line0))
        out = pd.DataFrame(table)
        order = [c for c in ("frame", "t", "t_file", "x", "y", "z", "qx", "qy", "qz", "qw") if c in out]
        out = out[order + [c for c in out.columns if c not in order]]
        _check_values(path, out, name, line0, unit="mm" if units is not None else None)
        if bucket is None:
            take.other.setdefault(kind, {})[name] = out
        else:
            getattr(take, bucket)[name] = out

    meta["frames"] = len(frames)
    meta["first_data_line"] = line0
    meta["first_frame"] = int(frame_int[0])
    meta["duration_s"] = float((frames[-1] - frames[0]) / rate) if len(frames) > 1 else 0.0
    meta["has_timecode"] = tc_col is not None
    meta["parents"] = {cell(name_row, j): cell(labelled["Parent"], j) for j in data_cols if cell(labelled.get("Parent", []), j)} if "Parent" in labelled else {}
    return take


def _require_columns(path, kind: str, name: str, bucket: str | None, table: dict, rot: dict, line: int, column: int) -> None:
    """A rigid body or marker whose header lost a Position (or a rigid body its Rotation) column
    cannot be used as one: say so here rather than fail later in whoever reads the table."""
    if bucket is None:
        return  # skeleton bones and other kinds: kept as they come
    missing = [f"Position {a.upper()}" for a in "xyz" if a not in table]
    if bucket == "rigid_bodies" and not rot:
        missing.append("Rotation")
    if missing:
        raise InputError(path, f"{kind} {name!r} has no {', '.join(missing)} column (incomplete header rows?)", line=line, column=column)


def _rotation_type_from_columns(type_row, kind_row, colnames, data_cols, cell) -> str:
    """Rotation Type for an export whose metadata row lacks it (Motive 1.22 and older): Euler
    angles when the rotation columns are X, Y, Z only, else quaternions. Motive's Euler export
    names no order then; XYZ is its first and default order (meta["rotation_type_assumed"])."""
    axes = {cell(colnames, j).upper() for j in data_cols if cell(kind_row, j).lower() == "rotation"}
    return "XYZ" if axes and "W" not in axes else "Quaternion"


def apply_length_units(take: MotiveTake, units: str) -> None:
    """Scale a unit-less take's lengths ("mm", "cm" or "m": what the caller knows the file's
    numbers are) to mm in place, and check them as a take with a units row is checked."""
    from .units import TO_MM, UNIT_NAMES

    if take.meta.get("position_units") != "file":
        raise ValueError("apply_length_units: this take's lengths are already in mm")
    k = TO_MM[units]
    for bucket in (take.rigid_bodies, take.rigid_body_markers, take.markers, *take.other.values()):
        for name, df in bucket.items():
            for col in ("x", "y", "z", "mean_marker_error"):
                if col in df:
                    df[col] = df[col] * k
            _check_values(take.path, df, name, take.meta.get("first_data_line", 1), unit="mm", given=UNIT_NAMES[units])
    take.meta["position_units"] = "mm"
    take.meta["length_units_applied"] = UNIT_NAMES[units]


def _colname(name_row, colnames, kind_row, j) -> str:
    def cell(row, k):
        return row[k] if k < len(row) else ""

    return " ".join(p for p in (cell(name_row, j), cell(kind_row, j), cell(colnames, j)) if p)


def _quaternion(path, rot: dict, euler: bool, rot_type: str, cols, line0) -> dict:
    from scipy.spatial.transform import Rotation

    n = len(next(iter(rot.values())))
    if euler:
        order = rot_type.upper()
        missing = [a for a in order if a.lower() not in rot]
        if missing:
            raise InputError(path, f"Rotation Type is {order} but the rotation has no {', '.join(missing)} column", line=line0 - 1, column=cols[0] + 1)
        angles = np.stack([rot.get(a.lower(), np.full(n, np.nan)) for a in order], axis=1)
        q = np.full((n, 4), np.nan)
        ok = ~np.isnan(angles).any(axis=1)
        if ok.any():
            # Motive's Euler angles: degrees, rotating (intrinsic) axes in the named order.
            q[ok] = Rotation.from_euler(order, angles[ok], degrees=True).as_quat()
    else:
        missing = [a.upper() for a in "xyzw" if a not in rot]
        if missing:
            raise InputError(path, f"Rotation Type is Quaternion but the rotation has no {', '.join(missing)} column", line=line0 - 1, column=cols[0] + 1)
        q = np.stack([rot[a] for a in "xyzw"], axis=1)
    return {"qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3]}


def _check_values(path, df: pd.DataFrame, name: str, line0: int, *, unit: str | None, given: str | None = None) -> None:
    """Refuse positions no lab can hold and rotations that are not rotations. ``unit`` None: the
    file's own numbers, judged as if mm (the smallest unit Motive writes, so the check cannot
    fire on a sane take whatever its unit is); ``given``: the unit the user named, for the message."""
    pos = df[[c for c in ("x", "y", "z") if c in df]].to_numpy()
    if pos.size:
        big = np.abs(pos) > MAX_ABS_POSITION_MM
        if big.any():
            i, k = (int(v) for v in np.argwhere(big)[0])
            what = f"{pos[i, k]:.1f} mm" if unit else f"{pos[i, k]:.1f} (no Length Units; even as mm)"
            also = f" with the units given as {given}" if given else ""
            raise InputError(path, f"{name}: position {'xyz'[k]} = {what} is absurd (beyond 100 m){also}", line=line0 + i)
    if "qw" in df:
        q = df[["qx", "qy", "qz", "qw"]].to_numpy()
        norm = np.linalg.norm(q, axis=1)
        bad = np.abs(norm - 1.0) > QUAT_NORM_TOL  # NaN compares False: untracked rows pass
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(path, f"{name}: quaternion norm {norm[i]:.4f} is far from 1", line=line0 + i)
