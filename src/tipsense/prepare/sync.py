"""Clock sync from the flood-light flash (seed 3.2.1): where it ends in each camera stream and in
the mocap stream, the bounds that leaves on the mocap-to-host offset and how sure the match is
(the refinement of the offset from how well pose explains images is tipsense.prepare.refine).

All functions are pure numpy on per-frame arrays so they can be tested on synthetic data; the
dataset builder feeds them what it measured while decoding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

# A flash must stand out: its drop at least this many times the largest other drop, else the
# stream holds two candidates of similar strength and we refuse to guess.
MIN_DROP_RATIO = 2.0
# ... and at least this many robust standard deviations of ordinary frame-to-frame change.
MIN_DROP_SIGMAS = 8.0
# A pixel at or above this (0-255) may be clipped; it carries no information about exposure.
CLIP_LEVEL = 250.0
# The mocap blackout must last at least this long to be the flood light, and the longest run of
# untracked samples must be this many times longer than any other run near the start.
MIN_BLACKOUT_S = 0.2
MIN_BLACKOUT_RATIO = 2.0
OFFSET_HINT = "give the clock offset by hand with --offset SECONDS (t_host = t_mocap + offset)"


@dataclass
class MocapFlash:
    """Where the tracking blackout ends in the mocap stream (mocap clock, s)."""

    last_untracked_s: float
    first_tracked_s: float
    start_s: float  # first untracked sample of the blackout
    last_tracked_before_s: float  # the tracked sample just before it
    run: tuple[int, int]  # sample indices [start, stop) of the blackout
    ratio: float  # blackout length / longest other run near the start

    @property
    def off_s(self) -> float:
        # The light went off somewhere between these two samples; the midpoint is unbiased.
        return 0.5 * (self.last_untracked_s + self.first_tracked_s)


@dataclass
class CameraFlash:
    """Where the flash sits in one camera stream (host clock, s)."""

    off_s: float  # best estimate of when the light went off
    off_lo_s: float  # it surely went off within [off_lo_s, off_hi_s]
    off_hi_s: float
    on_s: float  # when the light came on (frame resolution)
    drop_frame: int  # the largest drop is between this frame and the next
    drop_ratio: float  # flash drop / largest other drop (confidence)
    lit: np.ndarray  # per frame: did its exposure see the flash at all
    method: str  # "partial-frame" (sub-frame from a linear read-out) or "frame" (saturated)
    fractions: dict = field(default_factory=dict)  # frame index -> lit fraction, where measured
    on_lo_s: float = -np.inf  # the light surely came on within [on_lo_s, on_hi_s]
    on_hi_s: float = np.inf


def _below_full(levels: np.ndarray, lit: np.ndarray, k: int) -> bool:
    """Is lit frame k clearly darker than the fully lit frames (so partly lit)?"""
    inner = levels[lit]
    if inner.size < 5:
        return False
    full = float(np.median(inner))
    spread = max(1.0, 4.0 * _robust_sigma(np.diff(inner)))
    return bool(levels[k] < full - spread)


def _robust_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _linear(v: np.ndarray) -> np.ndarray:
    """Undo a display gamma of 2.2 (what camera pipelines apply), so light adds linearly."""
    return (np.clip(v, 0, 255) / 255.0) ** 2.2


def lit_fraction(thumb: np.ndarray, bright: np.ndarray, dark: np.ndarray) -> float | None:
    """Fraction of a frame's exposure the flash was on, from pixels that clip in neither reference.

    With the flash on for a fraction f of the exposure a pixel collects f*bright + (1-f)*dark
    light; after undoing the gamma that is linear in f. Pixels at or near clipping in the bright
    reference would make any f look like 1, so they are left out; when too few pixels are left
    (the flash saturates the whole image, as a flood light usually does) the answer is None:
    the read-out no longer says how much of the exposure was lit.
    """
    b, d, p = (_linear(a.astype(np.float64).ravel()) for a in (bright, dark, thumb))
    use = (bright.ravel() < CLIP_LEVEL - 10) & (dark.ravel() < CLIP_LEVEL - 10) & (b - d > 0.01)
    if use.mean() < 0.05 or use.sum() < 16:
        return None
    db = b[use] - d[use]
    return float(np.clip(np.dot(p[use] - d[use], db) / np.dot(db, db), 0.0, 1.0))


# Under a rolling shutter each band of rows has its own exposure window, so the lit fraction is
# read per band: this many bands from the top row to the bottom.
ROLLING_BANDS = 8


def _fit_edge(t: np.ndarray, frac: np.ndarray, exposure_s: float) -> float:
    """The falling-edge time that best explains the lit fractions of the exposures around it.

    An exposure over [t, t+E] sees the light for clip((t_off - t)/E, 0, 1) of its length (``t``:
    one start per fraction, a band's own under a rolling shutter). We search on a fine grid;
    where the fit is flat (the edge fell between two exposures) we take the middle of the flat
    stretch.
    """
    lo, hi = float(t.min()) - exposure_s, float(t.max()) + 2 * exposure_s
    grid = np.linspace(lo, hi, 4001)
    pred = np.clip((grid[:, None] - t[None, :]) / exposure_s, 0.0, 1.0)
    err = np.sum((pred - frac[None, :]) ** 2, axis=1)
    best = np.flatnonzero(err <= err.min() + 1e-3)  # flat within read-out noise
    return float(0.5 * (grid[best[0]] + grid[best[-1]]))


def _band_fractions(thumbs, frames, t, bright, dark, readout_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Each band of rows' exposure start and lit fraction in ``frames``: under a rolling shutter a
    band whose rows start d = readout x (its middle row / rows) after the frame's timestamp
    saw the flash over its own window. Bands too dark or clipped to read are left out."""
    rows = thumbs.shape[1]
    edges = np.linspace(0, rows, ROLLING_BANDS + 1).round().astype(int)
    starts, seen = [], []
    for k in frames:
        for r0, r1 in zip(edges[:-1], edges[1:]):
            f = lit_fraction(thumbs[k][r0:r1], bright[r0:r1], dark[r0:r1])
            if f is not None:
                starts.append(float(t[k]) + readout_s * 0.5 * (r0 + r1) / rows)
                seen.append(f)
    return np.array(starts), np.array(seen)


def find_camera_flash(
    levels: np.ndarray,
    t: np.ndarray,
    thumbs: np.ndarray,
    exposure_s: float,
    *,
    where: str,
    min_ratio: float = MIN_DROP_RATIO,
    readout_s: float = 0.0,
) -> CameraFlash:
    """Find the flash end (largest drop in mean intensity) and the lit frames in one camera stream.

    ``levels`` is the mean intensity per frame, ``t`` each frame's exposure start (host s),
    ``thumbs`` small grey images of real pixels (no averaging, so clipping stays visible),
    ``readout_s`` a rolling shutter's delay from the first row's exposure to the last's (0: all at once).
    Returns the edge as an interval that surely holds it, and a best estimate inside it: below a
    frame period when the partly lit frame can be read linearly, else the middle of that frame's
    exposure (a saturated read-out only says the light went off while it was exposed).
    """
    levels = np.asarray(levels, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    n = levels.size
    if n < 8:
        raise InputError(where, f"only {n} frames; too short to find the sync flash. {OFFSET_HINT}")
    diff = np.diff(levels)
    drops = -diff
    i = int(np.argmax(drops))
    best = drops[i]
    # The partly lit frame splits the drop over two steps, so the neighbours of the largest drop
    # belong to the same event.
    others = drops.copy()
    others[max(0, i - 1) : i + 2] = -np.inf
    second = float(max(others.max(), 0.0)) if n > 4 else 0.0
    sigma = _robust_sigma(diff)
    if best <= 0 or best < MIN_DROP_SIGMAS * max(sigma, 0.5):
        raise InputError(
            where,
            f"no sync flash found: the largest drop in mean intensity ({best:.1f} at frame {i + 1}) "
            f"does not stand out from ordinary frame-to-frame change (robust sigma {sigma:.2f}). {OFFSET_HINT}",
            frame=i + 1,
        )
    ratio = best / second if second > 0 else float("inf")
    if ratio < min_ratio:
        j = int(np.argmax(others))
        raise InputError(
            where,
            f"ambiguous sync flash: two intensity drops of similar strength, at frames {i + 1} "
            f"({best:.1f}) and {j + 1} ({second:.1f}). {OFFSET_HINT}",
            frame=i + 1,
        )
    frame_span = exposure_s + readout_s  # a frame's first row starts its exposure, its last row ends it this much later
    # Reference levels: a few surely-bright frames before the drop, surely-dark ones after it
    # (frames i and i+1 may be partly lit).
    b_idx = np.arange(max(0, i - 3), i)
    d_idx = np.arange(i + 2, min(n, i + 5))
    if b_idx.size == 0 or d_idx.size == 0:
        raise InputError(where, f"the sync flash is at the very edge of the video. {OFFSET_HINT}", frame=i)
    bright_level = float(np.median(levels[b_idx]))
    dark_level = float(np.median(levels[d_idx]))
    scale = bright_level - dark_level
    lf = (levels - dark_level) / scale  # monotone in the lit fraction, not linear in it

    # Lit frames: the run around the drop whose level rises clearly above the dark level.
    thr = max(0.01, 6.0 * sigma / scale)
    lit_any = lf > thr
    a = i
    while a > 0 and lit_any[a - 1]:
        a -= 1
    b = i + 1
    while b < n and lit_any[b]:
        b += 1
    lit = np.zeros(n, dtype=bool)
    lit[a:b] = True

    bright = np.median(thumbs[b_idx], axis=0)
    dark = np.median(thumbs[d_idx], axis=0)
    fractions = {}
    cand = np.array([i, i + 1])
    frac = [lit_fraction(thumbs[k], bright, dark) for k in cand]
    if all(f is not None for f in frac):
        fractions = {int(k): float(f) for k, f in zip(cand, frac)}
        starts, seen = t[cand], np.array(frac)
        if readout_s > 0:
            bands = _band_fractions(thumbs, cand, t, bright, dark, readout_s)
            # no band readable on its own: the frame's fraction, dated at its middle row
            starts, seen = bands if bands[0].size else (starts + 0.5 * readout_s, seen)
        off = _fit_edge(starts, seen, exposure_s)
        # The gamma model of the read-out may be off; keep a margin of a tenth of the exposure.
        lo, hi = off - 0.1 * exposure_s, off + 0.1 * exposure_s
        method = "partial-frame"
    else:
        # Saturated: the read-out no longer says how much of an exposure was lit, only whether it
        # saw the light at all. The last lit frame k started before the light went off, the first
        # dark one after it; a frame whose level stays clearly below the fully lit level cannot
        # have been lit for its whole exposure (its last row's included), so its end bounds the edge too.
        k = b - 1
        lo = float(t[k])
        hi = float(t[k + 1]) if k + 1 < n else float(t[k]) + frame_span
        if _below_full(levels, lit, k):
            hi = min(hi, float(t[k]) + frame_span)
        off = 0.5 * (lo + hi)
        method = "frame"
    # The rising edge the same way: the first lit frame a ended its exposure (its last row's) after
    # the light came on, the frame before it ended before; a partly lit first frame started after it.
    on_hi = float(t[a]) + frame_span
    on_lo = float(t[a - 1]) + frame_span if a > 0 else -np.inf
    if _below_full(levels, lit, a):
        on_lo = max(on_lo, float(t[a]))
    on = float(t[a]) if a > 0 else float(t[0])
    return CameraFlash(
        off_s=float(off), off_lo_s=float(lo), off_hi_s=float(hi), on_s=min(on, float(off)), drop_frame=i,
        on_lo_s=float(on_lo), on_hi_s=float(on_hi),
        drop_ratio=float(ratio), lit=lit, method=method, fractions=fractions,
    )


def runs_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the runs of True in a boolean array."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def find_mocap_flash(
    t: np.ndarray,
    tip_untracked: np.ndarray,
    base_untracked: np.ndarray | None = None,
    *,
    where: str,
    line_of=None,
    min_ratio: float = MIN_BLACKOUT_RATIO,
    flash_s: tuple[float, float] | None = None,
) -> MocapFlash:
    """The end of the tracking blackout: the longest run of untracked tip samples near the start.

    The flood light blinds the cameras of the mocap system, so every body drops out together;
    when the base is present its blackout confirms the tip's and, if it comes back earlier, it
    tightens the end (a body can stay lost a sample longer by chance, never come back early).
    ``flash_s``: how long the cameras saw the flash (shortest, longest, s). Where two runs are too
    alike in length to tell apart at the default bar (an occlusion nearly as long as the flash), the
    one that lasts as long as the flash is taken if it is the only one; its ``ratio`` is then
    infinite (no other run could be the flash).
    """
    t = np.asarray(t, dtype=np.float64)
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    horizon = t[0] + max(20.0, 0.3 * duration)
    runs = [r for r in runs_of(tip_untracked) if t[r[0]] <= horizon]
    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if not runs:
        raise InputError(where, f"no sync flash found: the tip is never untracked near the start (no tracking blackout). {OFFSET_HINT}")
    lengths = np.array([b - a for a, b in runs])
    order = np.argsort(-lengths, kind="stable")
    a, b = runs[order[0]]
    if rate <= 0 or (b - a) / rate < MIN_BLACKOUT_S:
        raise InputError(
            where,
            f"no sync flash found: the longest tracking blackout near the start lasts only {b - a} samples "
            f"({(b - a) / rate if rate else 0:.3f} s < {MIN_BLACKOUT_S} s). {OFFSET_HINT}",
            line=None if line_of is None else line_of(a),
        )
    second = int(lengths[order[1]]) if lengths.size > 1 else 0
    ratio = (b - a) / second if second else float("inf")
    # at the default bar or below only: a user who raises it asks for a blackout that stands out by
    # its length alone (--min-sync-confidence)
    if ratio < min_ratio <= MIN_BLACKOUT_RATIO and flash_s is not None:
        fits = [k for k in order if lengths_agree(flash_s, _run_length(runs[k], t), 1.0 / rate)]
        if len(fits) == 1 and (runs[fits[0]][1] - runs[fits[0]][0]) / rate >= MIN_BLACKOUT_S:
            a, b = runs[fits[0]]
            ratio = float("inf")
    if ratio < min_ratio:
        a2 = runs[order[1]][0]
        raise InputError(
            where,
            f"ambiguous sync flash: two tracking blackouts of similar length near the start "
            f"({b - a} samples from t={t[a]:.3f} s and {second} samples from t={t[a2]:.3f} s). {OFFSET_HINT}",
            line=None if line_of is None else line_of(a),
        )
    if base_untracked is not None:
        # The same holds for the start: a body can be lost a sample early by chance, never late.
        for a2, b2 in runs_of(base_untracked):
            if a2 < b and b2 > a and abs(b2 - b) <= 2 and abs(a2 - a) <= 2:
                a, b = max(a, a2), min(b, b2)
                break
    if b >= t.size:
        raise InputError(where, f"the tracking blackout lasts to the end of the take; no sync flash end. {OFFSET_HINT}")
    return MocapFlash(
        last_tracked_before_s=float(t[a - 1]) if a > 0 else -np.inf,
        last_untracked_s=float(t[b - 1]),
        first_tracked_s=float(t[b]),
        start_s=float(t[a]),
        run=(int(a), int(b)),
        ratio=float(ratio),
    )


def _intersect(intervals: list[tuple[float, float]]) -> tuple[float, float] | None:
    lo = max(a for a, _ in intervals)
    hi = min(b for _, b in intervals)
    return (lo, hi) if lo <= hi else None


def flash_offset_bounds(cams: list[CameraFlash], mocap: MocapFlash) -> tuple[float, float, list[str]]:
    """The clock offsets both flash edges allow, and which edges were used.

    Every camera shares the host clock, so the light went off (and came on) inside every camera's
    interval; their frame grids are a few ms apart, so together they pin an edge tighter than any
    one. The mocap brackets each edge between a tracked and an untracked sample. Each edge then
    bounds the offset on its own; both together bound it tighter. An edge whose intervals
    disagree (read-out model off) is left out rather than trusted.
    """
    m = mocap
    out: list[tuple[float, float]] = []
    used = []
    off = _intersect([(f.off_lo_s, f.off_hi_s) for f in cams])
    if off is not None:
        out.append((off[0] - m.first_tracked_s, off[1] - m.last_untracked_s))
        used.append("off")
    on = _intersect([(f.on_lo_s, f.on_hi_s) for f in cams])
    if on is not None and np.isfinite(m.last_tracked_before_s) and np.all(np.isfinite(on)):
        out.append((on[0] - m.start_s, on[1] - m.last_tracked_before_s))
        used.append("on")
    if out:
        both = _intersect(out)
        if both is not None:
            return float(both[0]), float(both[1]), used
        out, used = out[:1], used[:1]
        return float(out[0][0]), float(out[0][1]), used
    # The cameras disagree on the end: keep what any of them allows.
    lo = min(f.off_lo_s for f in cams) - m.first_tracked_s
    hi = max(f.off_hi_s for f in cams) - m.last_untracked_s
    return float(lo), float(hi), []


# The confidence a flash identification needs by default: 0.5 is a flash (and a blackout) at least
# twice as strong as any other candidate in its stream.
DEFAULT_MIN_CONFIDENCE = 0.5
# The flash sits near the start of a take: it must begin within this fraction of each recording.
FLASH_START_FRACTION = 0.5


def ratio_for_confidence(confidence: float) -> float:
    """The candidate ratio (strongest / next strongest) that gives ``confidence`` = 1 - 1/ratio."""
    return 1.0 / max(1e-9, 1.0 - float(confidence))


def identification_confidence(cams: list[CameraFlash], mocap: MocapFlash) -> float:
    """How surely the chosen flash is the flash, 0..1: 1 - 1/ratio for the weakest stream, where
    ratio is how much the chosen candidate stands out from the next one (inf: the only one)."""
    ratios = [f.drop_ratio for f in cams] + [mocap.ratio]
    return float(min(1.0 - 1.0 / r if np.isfinite(r) else 1.0 for r in ratios))


def camera_flash_span(cams: list[CameraFlash]) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The on and off intervals every camera allows (host s), or None when they share none."""
    on = _intersect([(f.on_lo_s, f.on_hi_s) for f in cams])
    off = _intersect([(f.off_lo_s, f.off_hi_s) for f in cams])
    return None if on is None or off is None else (on, off)


def mocap_flash_span(m: MocapFlash) -> tuple[tuple[float, float], tuple[float, float]]:
    """The on and off intervals the blackout allows (mocap s): the light went on after the last
    tracked sample and by the first untracked one, off after the last untracked and by the first
    tracked one."""
    return (m.last_tracked_before_s, m.start_s), (m.last_untracked_s, m.first_tracked_s)


def _length(on: tuple[float, float], off: tuple[float, float]) -> tuple[float, float]:
    """The shortest and longest a light can have lasted that went on in ``on`` and off in ``off``."""
    return off[0] - on[1], off[1] - on[0]


def _run_length(run: tuple[int, int], t: np.ndarray) -> tuple[float, float]:
    """How long a run [a, b) of untracked samples can have lasted, as ``mocap_flash_span`` bounds a blackout."""
    a, b = run
    before = float(t[a - 1]) if a > 0 else -np.inf
    after = float(t[b]) if b < t.size else np.inf
    return _length((before, float(t[a])), (float(t[b - 1]), after))


def camera_flash_length(cams: list[CameraFlash]) -> tuple[float, float] | None:
    """How long the cameras saw the flash (shortest, longest, s), from the edges every camera allows
    (or, where they share none, the tightest of each); None when its start is unknown."""
    span = camera_flash_span(cams)
    if span is None:
        on = (max(f.on_lo_s for f in cams), min(f.on_hi_s for f in cams))
        off = (max(f.off_lo_s for f in cams), min(f.off_hi_s for f in cams))
    else:
        on, off = span
    return _length(on, off) if np.all(np.isfinite(on)) else None


def lengths_agree(camera: tuple[float, float], mocap: tuple[float, float], mocap_period_s: float) -> bool:
    """Whether the cameras' flash and a mocap blackout can be one light, by their lengths. A body can
    be lost a sample early or late by chance: two samples and timestamp jitter are allowed."""
    tol = 2.0 * mocap_period_s + 0.005
    return not (camera[0] > mocap[1] + tol or mocap[0] > camera[1] + tol)


def flash_disagreements(
    cams: dict[str, CameraFlash],
    mocap: MocapFlash,
    *,
    video_span_s: tuple[float, float],
    mocap_span_s: tuple[float, float],
    frame_period_s: float,
    mocap_period_s: float,
) -> list[str]:
    """Why the flash the cameras saw and the blackout the mocap saw cannot be the same event
    (empty when they agree). Each stream was searched on its own; here they must tell one story:
    the cameras the same edges, the flash as long as the blackout, both near the start."""
    problems = []
    flashes = list(cams.values())
    # Cameras share the host clock; their edge intervals are strict up to timestamp jitter, so
    # edges more than a frame apart are two different events.
    offs = [f.off_s for f in flashes]
    if max(offs) - min(offs) > frame_period_s:
        problems.append("the cameras see the light go off at different times ("
                        + ", ".join(f"{c} {f.off_s:.3f} s" for c, f in cams.items()) + ")")
    span = camera_flash_span(flashes)
    if span is None:
        on_hi, off_lo = min(f.on_hi_s for f in flashes), max(f.off_lo_s for f in flashes)
    else:
        (_, on_hi), (off_lo, _) = span
    m_on, m_off = mocap_flash_span(mocap)
    cam_len = camera_flash_length(flashes)
    if cam_len is not None and np.isfinite(m_on[0]):
        m_len = _length(m_on, m_off)
        if not lengths_agree(cam_len, m_len, mocap_period_s):
            problems.append(f"the cameras' flash lasts {_mid(cam_len):.3f} s but the mocap blackout {_mid(m_len):.3f} s")
    for what, start, (lo, hi) in (("the cameras' flash starts {} % into the video", on_hi if np.isfinite(on_hi) else off_lo, video_span_s),
                                  ("the mocap blackout starts {} % into the mocap take", mocap.start_s, mocap_span_s)):
        where = (start - lo) / max(hi - lo, 1e-9)
        if where > FLASH_START_FRACTION:
            problems.append(what.format(f"{100 * where:.0f}") + " (a sync flash comes near the start)")
    return problems


def _mid(iv: tuple[float, float]) -> float:
    return 0.5 * (iv[0] + iv[1])


def describe_flash(cams: dict[str, CameraFlash], mocap: MocapFlash | None) -> str:
    """What each stream holds, in one line, for an error message: the cameras' flash (host clock)
    and the mocap's blackout (mocap clock), with times and lengths."""
    parts = []
    if cams:
        flashes = list(cams.values())
        on = min(f.on_s for f in flashes)
        off = float(np.median([f.off_s for f in flashes]))
        parts.append(f"cameras: flash {on:.3f}-{off:.3f} s host ({off - on:.3f} s; "
                     + ", ".join(f"{c} off {f.off_s:.3f} s, drop ratio {f.drop_ratio:.1f}" for c, f in cams.items()) + ")")
    else:
        parts.append("cameras: no flash found")
    if mocap is not None:
        parts.append(f"mocap: blackout {mocap.start_s:.3f}-{mocap.first_tracked_s:.3f} s mocap "
                     f"({mocap.first_tracked_s - mocap.start_s:.3f} s, {mocap.run[1] - mocap.run[0]} samples, "
                     + (f"{mocap.ratio:.1f}x the next longest run)" if np.isfinite(mocap.ratio) else "the only run)"))
    else:
        parts.append("mocap: no one blackout to take for the flash")  # none, or several alike (said before)
    return "; ".join(parts)
