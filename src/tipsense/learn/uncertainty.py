"""TipNet's trust in itself: the live-like run of a take, and the calibration after training.

:func:`run_take` runs one take exactly as the live estimator runs a stream: the cheap checks of
``tipsense.data.validity`` on every frame, the network with the state carried from the first frame to
the last, unfamiliar frames flagged and their sigma widened (and beyond the drop limit gated inside
the network), the state reset after a long run of frames the network did not read, and sigma grown
while coasting. Evaluation and calibration both use it, so the figures
they report are the live estimator's.

:func:`calibrate` fits, after training, everything a model needs to say how far to trust it:

1. the cheap checks' thresholds, from the training frames;
2. the familiarity of image features: their mean and spread over training frames, the
   novelty limit from a high quantile of the training and validation frames' novelty, and the drop
   limit, NOVELTY_DROP times it;
3. one temperature per position axis and one for the orientation sigma, chosen on the
   validation split so that the 68 % and 95 % intervals hold as often as they say, and pulled
   toward the head's own scale as if that were one more validation take;
4. how fast sigma grows while coasting, from validation takes with runs of frames dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..data import sequences as S
from ..data.validity import COAST_FRAMES, Coasting, Validity, check_frames, check_take, fit_checks
from .batching import rotation_targets
from .metrics import Z68, Z95, coverage
from .rollout import take_outputs

# The novelty limit: NOVELTY_MARGIN times the NOVELTY_QUANTILE of the training frames' or the
# validation frames' novelty, whichever is higher, and at least NOVELTY_FLOOR (training frames score
# about 1). Measured on two 15-take studies: every unseen take of the rig's own lighting scored at
# most 6.4 at its 99.8th percentile, a room at ambient 4 (the study draws 0..1.2) 24-39 at its median.
NOVELTY_QUANTILE = 0.998
NOVELTY_MARGIN = 2.0
NOVELTY_FLOOR = 4.0
# Frames up to NOVELTY_DROP times the limit are flagged but still read by the network. On the
# accuracy benchmark's unseen takes the camera stayed right well past the limit (a push take at
# 1.9x it: 12.2 mm² read, 125.6 coasting on the servo) and in a room four times brighter than
# any the study drew (tests/test_unfamiliar.py: 14.1 against 31.0 mm², 88 % of its frames
# flagged either way). The drop limit is a bound for frames nothing like the training frames; at
# 5x no test frame of six benchmark runs was dropped (docs/uncertainty.md).
NOVELTY_DROP = 5.0
TEMPERATURE_PRIOR_TAKES = 1.0  # see _shrink
COAST_GROWTH_FLOOR = 0.02  # sigma grows at least 2 % per coasted frame (+30 % at the reset)
_MAX_FIT_FRAMES = 4096


@dataclass
class TakeRun:
    """One take's live-like estimates, n frames."""

    pos: np.ndarray  # (n, 3) mm
    rot: np.ndarray | None  # (n, 3, 3)
    sigma_mm: np.ndarray  # (n, 3), coasting growth and the unfamiliar widening included
    sigma_deg: np.ndarray  # (n,)
    novelty: np.ndarray  # (n,)
    reason: np.ndarray  # (n,) object: '' where the estimate is valid
    run: np.ndarray  # (n,) frames in a row the network did not read, up to and including this one

    @property
    def valid(self) -> np.ndarray:
        return self.reason == ""


def take_reasons(seq: S.SequenceData, tk: S.Take, validity: Validity) -> np.ndarray:
    """The cheap checks' reasons for every frame of a take, and ``unpaired`` for frames whose
    cameras are further apart than half a frame."""
    frames = S.read_luma(seq, tk.luma_index)  # (n, cameras, h, w)
    reason = check_take(frames, validity.checks)
    reason[(reason == "") & ~tk.paired] = "unpaired"
    return reason


@torch.no_grad()
def run_take(model, seq: S.SequenceData, tk: S.Take, device, validity: Validity, *,
             dropped: np.ndarray | None = None, chunk: int = 256) -> TakeRun:
    """Every frame of one take, causally, as live. ``dropped`` (n,) bool marks extra frames as
    invalid (reason ``caller``), as calibration does to measure coasting."""
    reason = take_reasons(seq, tk, validity)
    if dropped is not None:
        reason[(reason == "") & dropped] = "caller"
    parts = list(take_outputs(model, seq, tk, device, chunk=chunk, valid=reason == "",
                              coast_limit=validity.coasting.max_frames))
    cat = lambda get: np.concatenate([get(o)[0].cpu().numpy() for o in parts]).astype(np.float64)  # noqa: E731
    used = cat(lambda o: o.used) > 0.5  # read by the network (the graph's own drop limit)
    novelty = cat(lambda o: o.novelty)
    reason[(reason == "") & (~used | (novelty > validity.novelty_limit))] = "unfamiliar"
    run = _runs(~used)
    scale = validity.sigma_factor(run, novelty, used)
    return TakeRun(pos=cat(lambda o: o.pos), rot=cat(lambda o: o.rot) if model.orientation else None,
                   sigma_mm=cat(lambda o: o.sigma_mm) * scale[:, None], sigma_deg=cat(lambda o: o.sigma_deg) * scale,
                   novelty=novelty, reason=reason, run=run)


def _runs(invalid: np.ndarray) -> np.ndarray:
    """For each frame, how many frames in a row up to and including it are invalid."""
    out = np.zeros(len(invalid), np.int64)
    n = 0
    for i, bad in enumerate(invalid):
        n = n + 1 if bad else 0
        out[i] = n
    return out


def rotation_error_deg(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(n, 3, 3) predicted and true rotations -> (n, 3) error rotation vector, degrees."""
    return np.degrees(Rotation.from_matrix(np.einsum("nji,njk->nik", pred, truth)).as_rotvec())


def _fit_scale(z: np.ndarray) -> float:
    """The factor on sigma that brings the 68 % and 95 % coverage of |error| / sigma = ``z`` closest
    to their nominal values (a log grid; least squares over the two)."""
    z = z[np.isfinite(z)]
    if z.size == 0:
        return 1.0
    grid = np.exp(np.linspace(np.log(0.05), np.log(50.0), 600))
    zs = np.sort(z)
    cov = lambda level: np.searchsorted(zs, level * grid, side="right") / zs.size  # noqa: E731
    cost = (cov(Z68) - 0.6827) ** 2 + (cov(Z95) - 0.95) ** 2
    return float(grid[int(np.argmin(cost))])


def _shrink(temperature: np.ndarray, takes: int) -> np.ndarray:
    """The validation temperature pulled toward 1 (the head's own scale, learned on the training
    takes' errors) as if that were TEMPERATURE_PRIOR_TAKES more validation takes.

    Frames of one take err together, so a validation split holds as many independent samples of
    "how wrong on a new take" as it has takes: two or three. Fitted on them alone, the temperature
    shrank the demo's z sigma 6x to what its two validation takes needed, and the 95 % interval then
    held for 57 % of the test frames; with the prior 95 %. Chosen among 0.5, 1 and 2 prior takes on
    three studies (docs/uncertainty.md), where 1 put all three in the 60-76 % / 90-98 % bands.
    """
    return np.sqrt((takes * np.square(temperature) + TEMPERATURE_PRIOR_TAKES) / (takes + TEMPERATURE_PRIOR_TAKES))


def _sample(idx: np.ndarray, limit: int) -> np.ndarray:
    idx = np.sort(idx)
    return idx if len(idx) <= limit else idx[np.linspace(0, len(idx) - 1, limit).round().astype(int)]


@torch.no_grad()
def _features(model, frames: np.ndarray, device, batch: int = 512) -> np.ndarray:
    """Image features of uint8 frames (N, cameras, H, W), in batches."""
    out = []
    for a in range(0, len(frames), batch):
        x = torch.from_numpy(frames[a:a + batch]).to(device).float().div_(255.0)
        out.append(model.image_features(x).cpu().numpy())
    return np.concatenate(out).astype(np.float64)


def fit_novelty(model, seq, takes, masks, device, checks) -> np.ndarray:
    """Set the model's novelty mean and scale from training frames' image features; returns those
    frames' novelty."""
    rows = np.concatenate([tk.luma_index[m & tk.ok] for tk, m in zip(takes, masks)])
    rows = rows[_sample(np.arange(len(rows)), _MAX_FIT_FRAMES)]
    frames = S.read_luma(seq, rows)
    z = _features(model, frames[check_frames(frames, None, checks) == ""], device)
    mean = z.mean(0)
    # Per-feature standardisation, not full whitening: whitening blows up the directions in which
    # the few training takes happen not to vary, and then flags every new take of the same rig
    # (measured: 100 % of an unseen take flagged under full whitening, 0 % standardised, while a
    # 13x brighter room still scores 7-9x the limit).
    scale = 1.0 / (z.std(0) + 1e-3 * (z.std(0).mean() + 1e-6))
    with torch.no_grad():
        model.novelty_mean.copy_(torch.from_numpy(mean.astype(np.float32)))
        model.novelty_scale.copy_(torch.from_numpy(scale.astype(np.float32)))
        # the model's own novelty (with per-image input standardisation it scores the images' mean
        # and spread apart), so the limit is set on the number the graph compares with it
        return model.novelty(torch.from_numpy(z.astype(np.float32)).to(model.novelty_mean.device)).cpu().numpy()


def _set_drop(model, drop: float) -> None:
    with torch.no_grad():
        model.novelty_drop.fill_(float(drop))


def calibrate(model, seq: S.SequenceData, takes: list[S.Take], masks: dict[str, list[np.ndarray]], device, *,
              seed: int = 0) -> tuple[Validity, dict]:
    """Fit the validity checks, novelty and sigma temperatures (see the module docstring); sets the
    model's buffers and returns the Validity for model.json and the calibration figures."""
    with torch.no_grad():  # start from the raw head, so that calibrating again gives the same model
        model.sigma_scale.copy_(model.target_std)
        model.sigma_rot_scale.fill_(float(np.degrees(1.0)))
    rows = np.concatenate([tk.luma_index[m & tk.ok].reshape(-1) for tk, m in zip(takes, masks["train"])])
    checks = fit_checks(S.read_luma(seq, _sample(rows, _MAX_FIT_FRAMES)))
    train_novelty = fit_novelty(model, seq, takes, masks["train"], device, checks)
    val = [(tk, m) for tk, m in zip(takes, masks["val"]) if (m & tk.ok).any()]
    # 1. novelty limit from the training and validation frames the cheap checks pass
    _set_drop(model, 1e30)
    validity = Validity(checks=checks, coasting=Coasting(max_frames=COAST_FRAMES, growth=0.0))
    runs = [run_take(model, seq, tk, device, validity) for tk, _ in val]
    val_novelty = np.concatenate([r.novelty[r.valid & m] for r, (tk, m) in zip(runs, val)])
    limit = float(max(NOVELTY_FLOOR, NOVELTY_MARGIN * max(np.quantile(train_novelty, NOVELTY_QUANTILE),
                                                           np.quantile(val_novelty, NOVELTY_QUANTILE))))
    _set_drop(model, NOVELTY_DROP * limit)
    validity = replace(validity, novelty_limit=limit, novelty_drop=NOVELTY_DROP * limit)
    # 2. temperatures on valid-flagged, labelled validation frames
    runs = [run_take(model, seq, tk, device, validity) for tk, _ in val]
    sel = [r.valid & m & tk.ok for r, (tk, m) in zip(runs, val)]
    z_pos = np.concatenate([np.abs(r.pos[s] - tk.xyz[s]) / r.sigma_mm[s] for r, s, (tk, _) in zip(runs, sel, val)])
    # one temperature per axis: the axes' errors differ in kind (x bends, y barely moves)
    t_pos = _shrink(np.array([_fit_scale(z_pos[:, k]) for k in range(3)]), len(val))
    t_rot = 1.0
    if model.orientation:
        z_rot = np.concatenate([np.abs(rotation_error_deg(r.rot[s], rotation_targets(tk.quat[s]))) / r.sigma_deg[s][:, None]
                                for r, s, (tk, _) in zip(runs, sel, val)])
        t_rot = float(_shrink(np.array(_fit_scale(z_rot.ravel())), len(val)))
    with torch.no_grad():
        model.sigma_scale.mul_(torch.from_numpy(t_pos.astype(np.float32)))
        model.sigma_rot_scale.mul_(t_rot)
    # 3. coasting growth: validation takes with runs of frames dropped
    rng = np.random.default_rng([seed, 12])
    z_coast, runs_coast = [], []
    for tk, m in val:
        dropped = _drop_plan(len(tk.t), rng)
        r = run_take(model, seq, tk, device, validity, dropped=dropped)
        s = (r.reason == "caller") & m & tk.ok
        z_coast.append(np.abs(r.pos[s] - tk.xyz[s]) / r.sigma_mm[s])
        runs_coast.append(np.repeat(r.run[s], 3))
    z_coast, runs_coast = np.concatenate(z_coast).ravel(), np.concatenate(runs_coast)
    # at least COAST_GROWTH_FLOOR: the longer the run, the older what the estimate rests on, even
    # where the validation takes' coasted frames were already covered without growth
    growth = max(COAST_GROWTH_FLOOR, _fit_growth(z_coast, runs_coast))
    validity = replace(validity, coasting=Coasting(max_frames=COAST_FRAMES, growth=growth))
    report = {"position_temperature": t_pos.tolist(), "orientation_temperature": t_rot, "novelty_limit": limit,
              "novelty_drop": NOVELTY_DROP * limit,
              "coasting_growth": growth, "validation_frames": int(sum(s.sum() for s in sel)),
              "validation_coverage": coverage(z_pos, np.broadcast_to(t_pos, z_pos.shape))}
    return validity, report


def _drop_plan(n: int, rng: np.random.Generator, every: int = 45) -> np.ndarray:
    """Runs of 1..COAST_FRAMES dropped frames, one starting about every ``every`` frames."""
    dropped = np.zeros(n, bool)
    a = int(rng.integers(0, every))
    while a < n:
        dropped[a:a + int(rng.integers(1, COAST_FRAMES + 1))] = True
        a += every + int(rng.integers(0, every))
    return dropped


def _fit_growth(z: np.ndarray, run: np.ndarray) -> float:
    """The growth g such that |error| / (sigma (1 + g run)) covers 95 % of coasted (frame, axis)
    pairs best (68 % too, by least squares), on a grid."""
    ok = np.isfinite(z)
    z, run = z[ok], run[ok]
    if z.size == 0:
        return 0.1
    best, best_cost = 0.0, np.inf
    for g in np.linspace(0.0, 1.0, 201):
        zz = z / (1 + g * np.minimum(run, COAST_FRAMES))
        cost = ((zz <= Z68).mean() - 0.6827) ** 2 + ((zz <= Z95).mean() - 0.95) ** 2
        if cost < best_cost:
            best, best_cost = float(g), cost
    return best
