"""Build a dataset folder (docs/formats.md) from raw sessions: decode every frame once into the
image cache, sync the clocks, clean and resample the mocap, and write table, labels and videos.

Everything goes into a temporary sibling of the output (tipsense.fsutil.atomic_dir), so a
failure never leaves a partial dataset, and an existing output folder is refused up front.
"""

from __future__ import annotations

import hashlib
import json
from concurrent.futures import ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pandas as pd
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from .. import __version__
from ..errors import InputError, OutputExistsError, TipsenseError, warn
from ..fsutil import atomic_dir, open_npy_memmap
from ..io.session import recording_start
from ..io.units import UNIT_NAMES
from ..io.video import RAW_SUFFIXES
from ..io.videowrite import VideoWriter
from . import clean, sync
from .decode import Stream, decode_stream
from .reduce import LUMA_FACTOR, LUMA_NAME, RESIZE_NAME, luma_size
from .sessions import LoadedSession, expand_sessions, load_raw_session, unique_ids
from .sync_policy import sync_session, truth_error_ms

SCHEMA = "tipsense.dataset/1"
LABEL_COLUMNS = ["frame_index", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "valid"]
REASONS = ("gap", "flash", "outside")


# ---------------------------------------------------------------------------------------------
# Labels


def _tip_in_base(ls: LoadedSession):
    """Tip pose in B at every mocap sample (single dropouts filled), and the base pose used."""
    tip_p = ls.tip[["x", "y", "z"]].to_numpy()
    tip_q = ls.tip[["qx", "qy", "qz", "qw"]].to_numpy()
    tip_p, tip_q, filled = clean.fill_single_gaps(tip_p, tip_q)
    base_q = None
    if ls.base is not None:
        bp = ls.base[["x", "y", "z"]].to_numpy()
        bq = ls.base[["qx", "qy", "qz", "qw"]].to_numpy()
        bp, bq, _ = clean.fill_single_gaps(bp, bq)
        if not np.isfinite(bp).all(axis=1).any():
            raise InputError(ls.session.mocap_file, "the base rigid body is never tracked")
        base = clean.base_pose_from_body(bp, bq)
        base_q = bq
    else:
        bp = ls.session.base_pose
        base = clean.base_pose_fixed(bp["p"], bp["q"])
    p_B, q_B = clean.to_base_frame(tip_p, tip_q, base, base_q)
    return p_B, q_B, base, filled


def _labels(ls, st: Stream, segments, t_m, sync_res, blackout, lit) -> pd.DataFrame:
    off = sync_res["mocap_to_host_s"]
    tf = st.t - off
    p, q, inside = clean.resample(tf, segments)
    tol = clean.SUBSAMPLE / (2.0 * sync_res["mocap_rate_hz"])
    near = clean.nearest_distance(tf, segments) <= tol + 1e-9
    reason = np.full(st.t.size, "", dtype=object)
    reason[~(inside & near)] = "gap"
    reason[(tf < t_m[0]) | (tf > t_m[-1])] = "outside"
    flash = np.zeros(st.t.size, dtype=bool)
    if blackout is not None:
        flash |= (tf > blackout[0]) & (tf < blackout[1])
    if lit is not None:
        flash |= lit  # any frame whose exposure saw the flash at all
    reason[flash] = "flash"
    valid = reason == ""
    p[~valid] = np.nan
    q[~valid] = np.nan
    df = pd.DataFrame(
        {
            "trajectory": ls.id,
            "session": ls.session.name,
            "camera": st.camera,
            "frame_index": np.arange(st.t.size, dtype=np.int64),
            "t": st.t,
            "x": p[:, 0],
            "y": p[:, 1],
            "z": p[:, 2],
            "qx": q[:, 0],
            "qy": q[:, 1],
            "qz": q[:, 2],
            "qw": q[:, 3],
        }
    )
    if ls.servo is not None:
        s = ls.servo
        ts = s["t"].to_numpy()
        sv = np.interp(st.t, ts, s["present_deg"].to_numpy())
        sv[(st.t < ts[0]) | (st.t > ts[-1])] = np.nan
        df["servo_deg"] = sv
    df["valid"] = valid
    df["invalid_reason"] = reason.astype(str)
    df["cache_index"] = np.arange(st.t.size, dtype=np.int64) + st.cache_start
    return df


# Take health: below these a take is suspicious (a warning, recorded in info.json).
MIN_VALID_FRACTION = 0.5
MIN_OVERLAP_FRACTION = 0.8


def _take_health(ls: LoadedSession, streams: dict[str, Stream], frames: list[pd.DataFrame], t_m: np.ndarray,
                 offset_s: float) -> list[str]:
    """Warnings for a take that prepared but looks wrong; a take with no valid frame is an error
    (it would add nothing but a silent hole to the dataset)."""
    total = sum(len(f) for f in frames)
    valid = int(sum(int(f["valid"].sum()) for f in frames))
    if valid == 0:
        why = pd.concat(frames)["invalid_reason"].value_counts().to_dict()
        raise InputError(ls.session.mocap_file, f"take {ls.id}: no valid frames out of {total} "
                         f"({', '.join(f'{k} {v}' for k, v in why.items())}); check the clock offset and the mocap")
    out = []
    if valid < MIN_VALID_FRACTION * total:
        out.append(f"only {valid} of {total} frames valid ({100 * valid / total:.0f} % < {100 * MIN_VALID_FRACTION:.0f} %)")
    v0 = min(float(st.t[0]) for st in streams.values())
    v1 = max(float(st.t[-1]) for st in streams.values())
    m0, m1 = float(t_m[0]) + offset_s, float(t_m[-1]) + offset_s
    overlap = max(0.0, min(v1, m1) - max(v0, m0)) / max(v1 - v0, 1e-9)
    if overlap < MIN_OVERLAP_FRACTION:
        out.append(f"video and mocap overlap for {100 * overlap:.0f} % of the video only "
                   f"(video {v0:.2f}-{v1:.2f} s, mocap {m0:.2f}-{m1:.2f} s on the host clock)")
    for w in out:
        warn(f"take {ls.id}: {w}")
    return out


def _blackout_interval(t_m: np.ndarray, run) -> tuple[float, float] | None:
    """The blackout as a gap on the mocap clock: from the last tracked sample before it to the
    first tracked one after."""
    if run is None:
        return None
    a, b = run
    return (float(t_m[a - 1]) if a > 0 else -np.inf, float(t_m[b]) if b < t_m.size else np.inf)


# ---------------------------------------------------------------------------------------------
# Outputs


def remux(src, dst: Path, times: np.ndarray) -> None:
    """Copy the camera's H.264 stream into an MP4 without re-encoding (raw .h264 gets its pts
    from the timecode file)."""
    raw = Path(src.video).suffix.lower() in RAW_SUFFIXES
    with av.open(str(src.video), format="h264" if raw else None) as inp:
        s_in = inp.streams.video[0]
        # Keep the source's time base so every pts (the host-clock exposure start) survives exactly;
        # the movie timescale must match it, or the MP4 edit list rounds the start to milliseconds.
        tb = Fraction(1, 90000) if raw or s_in.time_base is None else s_in.time_base
        options = {"fflags": "+bitexact", "movie_timescale": str(tb.denominator)}
        with av.open(str(dst), "w", format="mp4", options=options) as out:
            _copy_packets(inp, s_in, out, tb, times if raw else None)


def encode_frames(reader, dst: Path) -> None:
    """A camera without an H.264 stream to copy (a rosbag's JPEG or raw images) encoded into an MP4 on
    its own timestamps. H.264 in yuv420p needs an even size: an odd last row or column is dropped."""
    w, h = reader.width // 2 * 2, reader.height // 2 * 2
    with VideoWriter(dst, w, h, reader.fps or 30.0) as vw:
        for _, t, rgb in reader.frames():
            vw.write(np.ascontiguousarray(rgb[:h, :w]), t)


def _copy_packets(inp, s_in, out, tb, times) -> None:
    """Mux every packet of ``s_in`` into ``out``; with ``times`` (raw .h264), stamp them from it."""
    s_out = out.add_stream_from_template(s_in)
    s_out.time_base = tb
    i = 0
    for pkt in inp.demux(s_in):
        if pkt.size == 0:
            continue
        if times is not None:
            if i >= times.size:
                break
            pkt.pts = pkt.dts = int(round(times[i] / tb))
            pkt.time_base = tb
            i += 1
        elif pkt.dts is None:
            continue
        pkt.stream = s_out
        out.mux(pkt)


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    d = df[LABEL_COLUMNS].copy()
    d["valid"] = d["valid"].astype(int)
    d.to_csv(path, index=False, float_format="%.6f", lineterminator="\n")


def _recording_start(ls: LoadedSession) -> str | None:
    return recording_start(ls.session, ls.take.meta)


def prepare_dataset(
    sessions: list[Path],
    out: Path,
    *,
    tip: str = "tip",
    base: str = "base",
    offset: float | None = None,
    size: tuple[int, int] = (224, 224),
    progress: bool = True,
    threads: int | None = None,
    units: str | None = None,
    min_sync_confidence: float = sync.DEFAULT_MIN_CONFIDENCE,
    luma_factor: int = LUMA_FACTOR,
) -> dict:
    """Raw sessions (or study folders) -> one dataset folder at ``out``; returns the summary.

    ``offset`` (s, t_host = t_mocap + offset) replaces flash sync for every session;
    ``size`` is the cache's (width, height); ``threads`` the decoder threads (None: automatic);
    ``units`` ("mm", "cm", "m") the Motive exports' length unit, beating session.json and the file;
    ``min_sync_confidence`` (0..1) how clearly the flash must stand out in each stream;
    ``luma_factor`` the box reduction of TipNet's luma cache (an experiment's knob: models are
    trained and judged at LUMA_FACTOR, and the CLI has no option for it).
    """
    out = Path(out)
    if out.exists():
        raise OutputExistsError(out)
    if luma_factor < 1:
        raise TipsenseError(f"luma_factor {luma_factor!r}: expected a whole factor of at least 1")
    if units is not None and units not in UNIT_NAMES:
        raise TipsenseError(f"--units {units!r}: expected mm, cm or m")
    folders = expand_sessions([Path(p) for p in sessions])
    ids = unique_ids(folders)
    loaded = [load_raw_session(f, sid, tip, base, units) for f, sid in zip(folders, ids)]
    loaded.sort(key=lambda ls: ls.id)  # rows sorted by trajectory, so the cache is too
    total = sum(n for ls in loaded for _, n in ls.cams.values())
    w, h = size
    console = Console(stderr=True)
    bar = Progress(
        TextColumn("[bold]prepare[/] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=not progress or not console.is_terminal,
        transient=True,
    )
    tables, info_sessions = [], {}
    src_size = None
    fps_all = []
    with atomic_dir(out) as tmp:
        (tmp / "meta").mkdir()
        (tmp / "cache").mkdir()
        images = open_npy_memmap(tmp / "cache" / "images.npy", np.uint8, (total, h, w, 3))  # full disk: ENOSPC, not SIGBUS
        # One luma cache size for the whole dataset, from the first camera's source size (a camera of
        # another size must reduce to it by a whole factor: 960x720 does, 640x480 does not).
        lw, lh = luma_size(*loaded[0].source_size, luma_factor)
        luma = open_npy_memmap(tmp / "cache" / "luma.npy", np.uint8, (total, lh, lw))
        cursor = 0
        with bar:
            task = bar.add_task("", total=total)
            for ls in loaded:
                bar.update(task, description=ls.id)
                # The session's cameras decode at once, one thread each, into their own rows of
                # the caches: the work is FFmpeg's and torch's, which run without the GIL, and one
                # camera alone keeps about one core busy (the demo's study on 2 cores: 30.4 ->
                # 21.6 s, the same bytes). A camera's error is raised in camera order.
                starts = np.cumsum([cursor] + [n for _, n in ls.cams.values()])
                with ThreadPoolExecutor(max_workers=len(ls.cams)) as pool:
                    jobs = {cam: pool.submit(decode_stream, src, images, luma, int(a), n, (w, h),
                                             lambda k: bar.advance(task, k), threads, ls.readers.get(cam))
                            for (cam, (src, n)), a in zip(ls.cams.items(), starts)}
                    streams = {}
                    for cam, job in jobs.items():
                        st = job.result()
                        st.camera = cam
                        streams[cam] = st
                        src_size = src_size or (st.width, st.height)
                        fps_all.append(st.fps)
                cursor = int(starts[-1])
                tip_B, q_B, base_pose, filled = _tip_in_base(ls)
                t_m = ls.tip["t"].to_numpy()
                sres, lit = sync_session(ls, streams, tip_B, offset, min_sync_confidence)
                sres["truth_error_ms"] = truth_error_ms(ls, sres["mocap_to_host_s"])
                segments = clean.smooth_segments(t_m, tip_B, q_B)
                run = None
                if sres.get("mocap_blackout_s") is not None:
                    a = int(np.searchsorted(t_m, sres["mocap_blackout_s"][0]))
                    b = int(np.searchsorted(t_m, sres["mocap_blackout_s"][1]))
                    run = (a, b)
                blackout = _blackout_interval(t_m, run)
                tdir = tmp / "trajectories" / ls.id
                tdir.mkdir(parents=True)
                frames = []
                for cam, st in streams.items():
                    df = _labels(ls, st, segments, t_m, sres, blackout, lit.get(cam))
                    frames.append(df)
                    if cam in ls.readers:
                        encode_frames(ls.readers[cam], tdir / f"{cam}.mp4")
                    else:
                        remux(ls.session.cameras[cam], tdir / f"{cam}.mp4", st.t)
                    first = cam == sorted(streams)[0]
                    _write_csv(tdir / (f"{ls.id}.csv" if first else f"{ls.id}_{cam}.csv"), df)
                tables.extend(frames)
                take_warnings = _take_health(ls, streams, frames, t_m, sres["mocap_to_host_s"])
                counts = pd.concat(frames)["invalid_reason"].value_counts().to_dict()
                info_sessions[ls.id] = {
                    "path": str(Path(ls.session.path).resolve()),
                    "trajectory": ls.id,
                    "sync": _jsonable(sres),
                    "mocap": {
                        "file": str(ls.session.mocap_file.name),
                        "units": ls.units.units,  # what the file's lengths were in; labels are mm
                        "units_source": ls.units.source,  # file | flag | session.json | inferred
                        "units_reason": _jsonable(ls.units.reason),
                        "export_rate_hz": ls.take.meta.get("export_rate_hz"),
                        "tip": ls.tip_name,
                        "base_body": ls.base_name if ls.base is not None else None,
                        "single_samples_filled": int(filled),
                        "base": {
                            "source": base_pose.source,
                            "spread_mm": base_pose.spread_mm,
                            "spread_deg": base_pose.spread_deg,
                        },
                    },
                    "cameras": {c: {"frames": int(s.t.size), "fps": s.fps, "exposure_s": s.exposure_s, "readout_s": s.readout_s, "width": s.width, "height": s.height} for c, s in streams.items()},
                    "frames": {"total": int(sum(len(f) for f in frames)), "valid": int(sum(f["valid"].sum() for f in frames)), "invalid": {r: int(counts.get(r, 0)) for r in REASONS}},
                    "finger": ls.session.finger,
                    "start_time": _recording_start(ls),  # ISO 8601 or None: the time split's order
                    "warnings": take_warnings,
                }
        images.flush()
        luma.flush()
        del images, luma
        table = pd.concat(tables, ignore_index=True)
        if not any(ls.servo is not None for ls in loaded) and "servo_deg" in table:
            table = table.drop(columns="servo_deg")
        cols = ["trajectory", "session", "camera", "frame_index", "t", "x", "y", "z", "qx", "qy", "qz", "qw"]
        cols += ["servo_deg"] if "servo_deg" in table else []
        # What the take did, as session.json says ("free", "contact", ...): evaluate groups by it.
        conditions = {ls.id: ls.session.condition or "" for ls in loaded}
        table["condition"] = table["trajectory"].map(conditions).astype(str)
        cols += ["condition", "valid", "invalid_reason", "cache_index"]
        table = table[cols].sort_values(["trajectory", "camera", "frame_index"], kind="stable").reset_index(drop=True)
        if not (table["cache_index"].to_numpy() == np.arange(len(table))).all():
            raise AssertionError("cache order does not follow the table order")
        table.to_parquet(tmp / "frames.parquet", index=False)
        fingerprint = hashlib.sha256((tmp / "frames.parquet").read_bytes()).hexdigest()
        counts = table["invalid_reason"].value_counts().to_dict()
        info = {
            "schema": SCHEMA,
            "created_by": f"tipsense {__version__}",
            "fps": float(np.median(fps_all)),
            "cameras": sorted({c for ls in loaded for c in ls.cams}),
            "image_size": {"width": w, "height": h, "resize": RESIZE_NAME},
            "luma_size": {"width": lw, "height": lh, "factor": luma_factor, "resize": LUMA_NAME},
            "source_size": {"width": src_size[0], "height": src_size[1]},
            "units": {"position": "mm", "time": "s", "servo": "deg"},
            "frames": {"total": int(len(table)), "valid": int(table["valid"].sum()), "invalid": {r: int(counts.get(r, 0)) for r in REASONS}},
            "trajectories": [ls.id for ls in loaded],
            "sessions": info_sessions,
            "processing": {
                "smoothing": {"kind": "gaussian", "kernel": 2 * clean.SMOOTH_RADIUS + 1, "sigma": clean.SMOOTH_SIGMA},
                "subsample": clean.SUBSAMPLE,
                "label_tolerance_s": clean.SUBSAMPLE / (2.0 * float(np.median([s["sync"]["mocap_rate_hz"] for s in info_sessions.values()]))),
                # The bar each flash had to clear (None: --offset given, no flash sync).
                "min_sync_confidence": None if offset is not None else float(min_sync_confidence),
                "fill": "single missing samples: linear (position), SLERP (orientation)",
            },
            "fingerprint": fingerprint,
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    return _summary(out, info)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, (np.floating, float)):
        v = float(d)
        return v if np.isfinite(v) else None
    if isinstance(d, np.integer):
        return int(d)
    return d


def _summary(out: Path, info: dict) -> dict:
    return {
        "dataset": str(out),
        "frames": info["frames"],
        "trajectories": info["trajectories"],
        "sessions": {
            sid: {
                "mocap_to_host_s": s["sync"]["mocap_to_host_s"],
                "method": s["sync"]["method"],
                "confidence": s["sync"]["confidence"],
                "truth_error_ms": s["sync"].get("truth_error_ms"),
                "frames": s["frames"],
                "warnings": s.get("warnings", []),
            }
            for sid, s in info["sessions"].items()
        },
    }
