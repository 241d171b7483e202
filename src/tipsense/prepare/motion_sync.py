"""Clock-offset refinement from motion alone: the pictures change when the tip moves, whatever the
pictures look like. The mean absolute frame-to-frame change of each camera's downscaled grey frames
(at a few scales) is correlated with how far the mocap tip moved between the same two exposures,
over candidate offsets around the flash's; the best offset comes with its own confidence (the peak
correlation, its sharpness and a jackknife error over parts of the take), and the flash alone
stands where the take barely moves.

Pure numpy/scipy on per-frame arrays, like tipsense.prepare.sync, so it can be tested on synthetic
takes and fed by the dataset builder from what it decodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import block_diag

# Candidate offsets are searched this far beyond the flash's bounds on each side, so the
# correlation's peak is seen with its flanks; an answer outside the bounds is still refused.
SEARCH_MARGIN_S = 0.030
GRID_STEP_S = 0.00025
# The sub-grid peak: a parabola least-squares fitted to the correlation within this of the best
# grid point (the curve is smooth on this scale; a wider fit averages out the bumps).
PEAK_FIT_HALF_WIDTH_S = 0.004
# The take is cut into this many consecutive parts for the jackknife error of the peak.
JACKKNIFE_PARTS = 8
# Below these the motion says too little and the flash's offset stands: the peak correlation of
# image change with tip displacement, and its rise above the correlation one frame period away
# (a peak that flat cannot place the offset within a frame).
MIN_PEAK_CORRELATION = 0.3
MIN_SHARPNESS = 0.002
# ... and the motion's jackknife error must be below this, and below half the flash's own standard
# error: a refinement that is not clearly better than the flash is no refinement.
MAX_JACKKNIFE_S = 0.005
# Image change is measured at this many scales, each half the size of the one before: a fine scale
# saturates when the picture moves by more than its texture's grain between two frames, a coarse
# one hardly sees small motions, and a least-squares mix of them follows the tip's displacement over
# the whole range (one scale alone bends the relation, and the bend moved the peak by milliseconds).
CHANGE_SCALES = 4
# Pairs of frames that need the mocap tip tracked at both exposures, in every candidate offset.
MIN_PAIRS = 60
# The mocap tip is read through a Gaussian kernel (this many samples wide, sigma) evaluated at each
# exposure's own time, not by linear interpolation between samples: interpolated noise is half as
# large midway between two samples as on one, and frames sit at a nearly fixed phase of the mocap
# grid (30 against 60 Hz), so each candidate offset would see another noise level in the tip's
# displacement and the correlation would favour some phases, a bias that has nothing to do with time.
# A kernel of 1.5 samples has the same noise at every phase; symmetric, it moves nothing in time.
KERNEL_SAMPLES = 1.5
# A lost sample under the kernel is left out (the rest re-weighted) while the samples left carry at
# least this share of its weight less than all (a single dropout at the kernel's edge, not a gap).
KERNEL_MISSING = 0.2


@dataclass
class CameraMotion:
    """One camera's motion signal: ``t`` exposure starts (host s, N frames), ``change`` the image change
    between frames k and k+1 ((N-1,) or (N-1, scales): :func:`image_change`), ``exposure_s``,
    ``usable`` which of the N-1 pairs may be used (False around the flash, or wherever the pictures
    change for another reason); ``readout_s`` a rolling shutter's delay from the first row to the
    last (0: all rows at once)."""

    t: np.ndarray
    change: np.ndarray
    exposure_s: float
    usable: np.ndarray | None = None
    readout_s: float = 0.0


@dataclass
class MotionSync:
    offset_s: float  # t_host = t_mocap + offset_s
    method: str  # "motion" (the correlation placed it) or "flash" (the flash's offset stands)
    bounds_s: tuple[float, float]  # where the offset is: flash bounds, or motion estimate +- 3 jackknife errors within them
    uncertainty_s: float  # one standard error (motion: jackknife; flash: half its window / sqrt(3), a uniform's sd)
    flash_offset_s: float
    peak_correlation: float | None = None
    sharpness: float | None = None
    jackknife_s: float | None = None
    n_pairs: int = 0
    reason: str = ""  # why the flash stands, when it does
    grid_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    correlation: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def as_dict(self) -> dict:
        """JSON-ready summary (for meta/info.json's sync block)."""
        return {"offset_s": self.offset_s, "method": self.method, "bounds_s": list(self.bounds_s),
                "uncertainty_s": self.uncertainty_s, "flash_offset_s": self.flash_offset_s,
                "peak_correlation": self.peak_correlation, "sharpness": self.sharpness,
                "jackknife_s": self.jackknife_s, "n_pairs": self.n_pairs, "reason": self.reason}


def picture_time(t, exposure_s: float, readout_s: float = 0.0):
    """When pictures whose exposures start at ``t`` show the scene: a picture shows it over its
    exposure, so at about the exposure's middle, and under a rolling shutter at its middle row's."""
    return t + 0.5 * (exposure_s + readout_s)


def grey_small(rgb: np.ndarray, factor: int = 4) -> np.ndarray:
    """HxWx3 (or HxW) uint8 (or any integers or floats) -> float32 grey, block-averaged by
    ``factor`` (the edge rows and columns that do not fill a block are dropped). Averaging, unlike
    picking pixels, keeps sensor noise out of the motion signal."""
    a = np.asarray(rgb)
    if a.ndim == 2:
        a = a[:, :, None]
    c = a.shape[2]
    h, w = (a.shape[0] // factor) * factor, (a.shape[1] // factor) * factor
    # Exact integer sums, the block's rows first (contiguous adds), then its columns and channels:
    # every frame of every camera passes here, and the float mean over the channels then the
    # blocks cost 4.2 ms a 480x360 frame, most of decoding it; this takes 0.2.
    exact = np.issubdtype(a.dtype, np.integer)
    total = np.int64 if exact else np.float64
    wide = np.uint16 if a.dtype == np.uint8 and factor * 255 <= np.iinfo(np.uint16).max else total
    rows = a[:h, :w].reshape(h // factor, factor, w * c).sum(axis=1, dtype=wide)
    blocks = rows.reshape(h // factor, w // factor, factor * c).sum(axis=2, dtype=total)
    n = factor * factor * c
    return blocks.astype(np.float32) / np.float32(n) if exact else (blocks / n).astype(np.float32)


def image_change(frames: np.ndarray, scales: int = CHANGE_SCALES) -> np.ndarray:
    """(N, h, w) downscaled grey frames -> (N-1, scales): the mean absolute change from each frame to
    the next, at the frames' size and at ``scales - 1`` successive halvings (while at least 4 pixels
    remain across)."""
    f = np.asarray(frames, dtype=np.float32)
    out = []
    for _ in range(scales):
        out.append(np.abs(np.diff(f.reshape(len(f), -1), axis=0)).mean(axis=1))
        h, w = (f.shape[1] // 2) * 2, (f.shape[2] // 2) * 2
        if min(h, w) < 8:
            break
        f = f[:, :h, :w].reshape(len(f), h // 2, 2, w // 2, 2).mean(axis=(2, 4))
    return np.stack(out, axis=1)


def _kernel_positions(t: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The mocap positions ``p`` (M, 3) at times ``t`` read at times ``q`` (any shape) through a
    Gaussian kernel of KERNEL_SAMPLES samples over the tracked samples; NaN where untracked samples
    (or the take's ends) take more than KERNEL_MISSING of the kernel's weight."""
    t = np.asarray(t, dtype=np.float64)
    sigma = KERNEL_SAMPLES * float(np.median(np.diff(t)))
    reach = int(np.ceil(3 * KERNEL_SAMPLES))
    idx = np.searchsorted(t, q)[..., None] + np.arange(-reach, reach + 1)  # (..., window)
    inside = (idx >= 0) & (idx < t.size)
    idx = np.clip(idx, 0, t.size - 1)
    w_all = np.exp(-0.5 * ((t[idx] - q[..., None]) / sigma) ** 2)
    tracked = np.all(np.isfinite(p), axis=1)
    w = np.where(inside & tracked[idx], w_all, 0.0)
    total = w.sum(axis=-1)
    out = np.einsum("...k,...kc->...c", w, np.nan_to_num(p)[idx]) / np.where(total > 0, total, 1.0)[..., None]
    out[total < (1.0 - KERNEL_MISSING) * w_all.sum(axis=-1)] = np.nan
    return out


def _fit_rows(design: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Multiple correlation (sqrt of R²) of each row of ``y`` (grid, n) with the columns of
    ``design`` (n, k; it holds the intercepts)."""
    u, sv, _ = np.linalg.svd(design, full_matrices=False)
    q = u[:, sv > 1e-9 * sv[0]]  # an orthonormal basis of what the columns span (scales may coincide)
    resid = y - (y @ q) @ q.T
    yc = y - y.mean(axis=1, keepdims=True)
    den = (yc**2).sum(axis=1)
    r2 = np.where(den > 0, 1.0 - (resid**2).sum(axis=1) / np.where(den > 0, den, 1.0), 0.0)
    return np.sqrt(np.clip(r2, 0.0, 1.0))


def _peak(grid: np.ndarray, r: np.ndarray) -> tuple[float, int]:
    """The sub-grid maximum of r over grid: a parabola fitted near the best grid point."""
    g = int(np.argmax(r))
    near = np.abs(grid - grid[g]) <= PEAK_FIT_HALF_WIDTH_S
    if near.sum() >= 3 and 0 < g < grid.size - 1:
        a, b, _ = np.polyfit(grid[near] - grid[g], r[near], 2)
        if a < 0:
            shift = -b / (2 * a)
            if abs(shift) <= PEAK_FIT_HALF_WIDTH_S:
                return float(grid[g] + shift), g
    return float(grid[g]), g


def _pairs(cam: CameraMotion, grid: np.ndarray, mocap_t: np.ndarray, tip: np.ndarray):
    """(image change, tip displacement (grid, pairs), pair midpoints) of the pairs usable at every offset."""
    t = np.asarray(cam.t, dtype=np.float64)
    centre = picture_time(t, cam.exposure_s, cam.readout_s)
    usable = np.ones(t.size - 1, dtype=bool) if cam.usable is None else np.asarray(cam.usable, dtype=bool)
    change = np.asarray(cam.change, dtype=np.float64)
    change = change[:, None] if change.ndim == 1 else change
    # the tip at each exposure's middle on the mocap clock, per candidate offset (grid, frames): a
    # pair's second frame is the next pair's first, so each is read once
    at = _kernel_positions(mocap_t, tip, centre[None, :] - grid[:, None])
    d = np.linalg.norm(at[:, 1:] - at[:, :-1], axis=-1)
    ok = usable & np.all(np.isfinite(change), axis=1) & np.all(np.isfinite(d), axis=0)
    return change[ok], d[:, ok], 0.5 * (centre[:-1] + centre[1:])[ok]


def motion_offset(cameras: list[CameraMotion], mocap_t: np.ndarray, tip_pos: np.ndarray, *,
                  flash_offset_s: float, flash_bounds_s: tuple[float, float]) -> MotionSync:
    """The mocap-to-host offset that best lines up image change with tip motion, within the flash's
    bounds; the flash's own offset (with its bounds) where the motion says too little.

    ``tip_pos`` (M, 3) mm at ``mocap_t`` (mocap clock, NaN where untracked), in any fixed frame: only
    distances are used. At each candidate offset the tip's displacement between the two exposures
    of every usable pair is regressed on the pair's image changes (each camera with its own
    coefficients and intercept: cameras differ in contrast); the offset with the best fit wins.
    """
    lo, hi = float(flash_bounds_s[0]), float(flash_bounds_s[1])
    half = 0.5 * (hi - lo)
    flash_sd = half / np.sqrt(3.0)
    grid = np.arange(lo - SEARCH_MARGIN_S, hi + SEARCH_MARGIN_S + GRID_STEP_S / 2, GRID_STEP_S)
    mt, tip = np.asarray(mocap_t, dtype=np.float64), np.asarray(tip_pos, dtype=np.float64)
    blocks, ys, mids = [], [], []
    for cam in cameras:
        x, y, mid = _pairs(cam, grid, mt, tip)
        if x.shape[0] < 2:
            continue
        blocks.append(np.column_stack([np.ones(x.shape[0]), (x - x.mean(axis=0)) / np.maximum(x.std(axis=0), 1e-12)]))
        ys.append(y)
        mids.append(mid)

    def flash(reason: str, **extra) -> MotionSync:
        return MotionSync(offset_s=float(flash_offset_s), method="flash", bounds_s=(lo, hi), uncertainty_s=float(flash_sd),
                          flash_offset_s=float(flash_offset_s), reason=reason, **extra)

    n = int(sum(b.shape[0] for b in blocks))
    if n < MIN_PAIRS:
        return flash(f"only {n} frame pairs with the tip tracked (< {MIN_PAIRS})", n_pairs=n)
    design, y, mid = block_diag(*blocks), np.concatenate(ys, axis=1), np.concatenate(mids)
    r = _fit_rows(design, y)
    best, g = _peak(grid, r)
    period = float(np.median(np.concatenate([np.diff(c.t) for c in cameras])))
    away = np.interp([best - period, best + period], grid, r)
    sharp = float(r[g] - away.mean())
    # Jackknife over consecutive parts of the take: each part left out in turn.
    order = np.argsort(mid)
    parts = np.array_split(order, JACKKNIFE_PARTS)
    loo = []
    for k in range(JACKKNIFE_PARTS):
        keep = np.concatenate([p for j, p in enumerate(parts) if j != k])
        loo.append(_peak(grid, _fit_rows(design[keep], y[:, keep]))[0])
    loo = np.array(loo)
    jack = float(np.sqrt((JACKKNIFE_PARTS - 1) / JACKKNIFE_PARTS * np.sum((loo - loo.mean()) ** 2)))
    stats = dict(peak_correlation=float(r[g]), sharpness=sharp, jackknife_s=jack, n_pairs=n, grid_s=grid, correlation=r)
    if r[g] < MIN_PEAK_CORRELATION:
        return flash(f"the tip's motion hardly explains the image change (peak correlation {r[g]:.2f} < {MIN_PEAK_CORRELATION})", **stats)
    if sharp < MIN_SHARPNESS:
        return flash(f"the correlation's peak is flat ({sharp:.4f} above a frame period away < {MIN_SHARPNESS})", **stats)
    if g == 0 or g == grid.size - 1:
        return flash("the correlation still rises at the end of the search window", **stats)
    limit = min(MAX_JACKKNIFE_S, 0.5 * flash_sd)
    if jack > limit:
        return flash(f"parts of the take disagree (jackknife error {1000 * jack:.2f} ms > {1000 * limit:.2f} ms)", **stats)
    if not lo - 3 * jack <= best <= hi + 3 * jack:
        return flash(f"the motion's offset {best:.4f} s lies outside the flash's bounds [{lo:.4f}, {hi:.4f}] s", **stats)
    best = float(np.clip(best, lo, hi))
    return MotionSync(offset_s=best, method="motion", bounds_s=(max(lo, best - 3 * jack), min(hi, best + 3 * jack)),
                      uncertainty_s=jack, flash_offset_s=float(flash_offset_s), **stats)
