"""Which frames an estimate may rest on, and what happens through the ones it may not.

Cheap checks run on the model's own small grey frames before the network, one reason per frame
(the first that applies, in this order):

- ``corrupt``: the decoder could not read the frame, or it is one flat value (a broken stream);
- ``flash``: the whole frame far brighter than any training frame (the sync flash, a lamp);
- ``saturated``: a larger share of clipped pixels (>= 250) than the training frames ever had;
- ``dark``: far darker than any training frame (the LED off, the tube covered);
- ``frozen``: bit for bit the camera's previous frame (a stalled driver repeats its buffer; a real
  sensor's noise never does; the twin's codec repeats a frame about 1 in 7000).

The model's own evidence comes after: ``unfamiliar`` is a frame whose image features lie further
from the training frames' than ``novelty_limit`` (TipNet's novelty output; the limit is set on the
validation split). Callers add ``unpaired`` (cameras further apart than half a frame) and
``caller`` (the caller said valid=False).

An unfamiliar frame is not trusted (its estimate is flagged, its sigma widened by
``sqrt(novelty / novelty_limit)``), but the network still reads it up to ``novelty_drop``, a few
times the limit: on unseen takes of the twin the camera was right where the limit flagged whole
takes (a push take at 1.9x the limit: 125.6 mm² coasting on the servo, 12.2 reading the camera;
docs/uncertainty.md). Beyond ``novelty_drop`` the frame is treated like an invalid one.

The thresholds are fitted on the training frames (:func:`fit_checks`) and stored in model.json
under ``validity``; a model without them (trained before this existed) gets :data:`DEFAULT_CHECKS`.

Coasting: an invalid (or dropped) frame does not update TipNet's state; the estimate comes from
the held state and the servo angle, and its sigma grows with the run length (``sigma * (1 +
growth * n)``, growth fitted on the validation split). After more than ``max_frames`` such frames
in a row the state is reset: the recent past it holds is too old to mean anything.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError

REASONS = ("corrupt", "flash", "saturated", "dark", "frozen", "unfamiliar", "unpaired", "caller")
CLIPPED = 250  # a pixel at or above this is clipped by the sensor / tone curve
COAST_FRAMES = 15  # 0.5 s at 30 fps: long enough for a flash's edge frames, short against a motion


@dataclass(frozen=True)
class FrameChecks:
    """Thresholds of the cheap checks, on the model's grey input (0..255)."""

    flash_mean: float = 200.0  # frame mean above this: flash
    saturated_share: float = 0.05  # share of clipped pixels above this: saturated
    dark_mean: float = 8.0  # frame mean below this: dark
    flat_range: float = 2.0  # brightest minus darkest pixel at most this (and not dark or flash): corrupt

    def to_json(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


DEFAULT_CHECKS = FrameChecks()


@dataclass(frozen=True)
class Coasting:
    max_frames: int = COAST_FRAMES
    growth: float = 0.1  # sigma grows by this fraction of itself per frame of the run

    def scale(self, run: np.ndarray | int) -> np.ndarray:
        """Factor on the network's sigma for an estimate ``run`` frames into a run of invalid
        frames (0: a valid frame, factor 1)."""
        return 1.0 + self.growth * np.minimum(np.asarray(run, np.float64), self.max_frames)

    def to_json(self) -> dict[str, float]:
        return {"max_frames": int(self.max_frames), "growth": float(self.growth)}


@dataclass(frozen=True)
class Validity:
    """Everything model.json's ``validity`` holds."""

    checks: FrameChecks = field(default_factory=FrameChecks)
    novelty_limit: float = float("inf")  # above it: flagged unfamiliar, sigma widened
    coasting: Coasting = field(default_factory=Coasting)
    # above it the network drops the frame's image features (TipNet's ``novelty_drop`` buffer)
    novelty_drop: float = float("inf")

    def read_by_network(self, novelty: np.ndarray | float) -> np.ndarray:
        """Whether a frame that passed the cheap checks is read by the network at this novelty."""
        return np.asarray(novelty) <= self.novelty_drop

    def unfamiliar_scale(self, novelty: np.ndarray | float) -> np.ndarray:
        """Factor on the sigma of a frame the network read: 1 up to ``novelty_limit``, then the
        square root of how many times the limit the frame's novelty is."""
        ratio = np.asarray(novelty, np.float64) / self.novelty_limit if np.isfinite(self.novelty_limit) else 0.0
        return np.sqrt(np.maximum(ratio, 1.0))

    def sigma_factor(self, run: np.ndarray | int, novelty: np.ndarray | float, read: np.ndarray | bool) -> np.ndarray:
        """Factor on the network's sigma: grown by ``run`` frames of coasting, and for a frame the
        network ``read``, widened by its unfamiliarity."""
        return self.coasting.scale(run) * np.where(read, self.unfamiliar_scale(novelty), 1.0)

    def to_json(self) -> dict[str, Any]:
        finite = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
        return {"checks": self.checks.to_json(), "novelty_limit": finite(self.novelty_limit),
                "novelty_drop": finite(self.novelty_drop), "coasting": self.coasting.to_json()}

    @classmethod
    def from_meta(cls, meta: dict[str, Any], where=None) -> Validity:
        """From model.json's ``validity`` (defaults where it has none); an InputError naming
        ``where`` (the model.json or .onnx file) for keys or values it cannot use."""
        v = meta.get("validity") or {}
        try:
            limit = float("inf") if v.get("novelty_limit") is None else float(v["novelty_limit"])
            # a model.json without the drop limit was written when flagging and dropping were one limit
            drop = limit if v.get("novelty_drop") is None else float(v["novelty_drop"])
            return cls(checks=FrameChecks(**{k: float(x) for k, x in (v.get("checks") or {}).items()}),
                       novelty_limit=limit, novelty_drop=drop,
                       coasting=Coasting(**(v.get("coasting") or {})))
        except (TypeError, ValueError, AttributeError) as e:
            raise InputError(where, f"validity: {e} (a model written by another tipsense version? retrain it, "
                                    f"or train it again with --resume to recalibrate)") from None


def frame_statistics(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame mean, range (max - min) and clipped share of uint8 frames (..., H, W): integer
    reductions only, a few microseconds per frame (the live path runs them on every frame)."""
    flat = frames.reshape(*frames.shape[:-2], -1)
    n = flat.shape[-1]
    return {"mean": flat.sum(-1, dtype=np.uint64) / n,
            "range": flat.max(-1).astype(np.int16) - flat.min(-1),
            "clipped": np.count_nonzero(flat >= CLIPPED, axis=-1) / n}


def fit_checks(frames: np.ndarray) -> FrameChecks:
    """Thresholds from training frames (N, H, W) uint8: each far outside what they ever showed, so a
    good frame is practically never flagged; where the data says little, the defaults stand."""
    st = frame_statistics(frames)
    hi, lo = float(np.percentile(st["mean"], 99.9)), float(np.percentile(st["mean"], 0.1))
    return FrameChecks(
        flash_mean=hi + 0.5 * (255.0 - hi),  # half way from the brightest training frame to white
        saturated_share=float(max(DEFAULT_CHECKS.saturated_share, 2.0 * np.percentile(st["clipped"], 99.9))),
        dark_mean=0.4 * lo,
        flat_range=float(min(DEFAULT_CHECKS.flat_range, 0.25 * np.percentile(st["range"], 0.1))),
    )


def _rules(st: dict[str, np.ndarray], frozen, checks: FrameChecks) -> list[tuple[str, np.ndarray | None]]:
    """(reason, per-camera failure) from the most telling reason to the least."""
    lit = (st["mean"] >= checks.dark_mean) & (st["mean"] <= checks.flash_mean)
    return [("corrupt", (st["range"] <= checks.flat_range) & lit),
            ("flash", st["mean"] > checks.flash_mean),
            ("saturated", st["clipped"] > checks.saturated_share),
            ("dark", st["mean"] < checks.dark_mean),
            ("frozen", frozen)]


def check_frames(frames: np.ndarray, previous: np.ndarray | None, checks: FrameChecks) -> np.ndarray:
    """Reasons for frames (N, cameras, H, W) uint8, '' where all checks pass. ``previous`` is each
    frame's predecessor on the same cameras (N, cameras, H, W), or None for a stream's first."""
    frozen = None if previous is None else \
        (frames.reshape(*frames.shape[:2], -1) == previous.reshape(*previous.shape[:2], -1)).all(-1)
    reason = np.full(frames.shape[0], "", dtype=object)
    for name, bad in reversed(_rules(frame_statistics(frames), frozen, checks)):  # the most telling last: it wins
        if bad is not None:
            reason[bad.any(axis=1)] = name
    return reason


def check_moment(frames: np.ndarray, previous: np.ndarray | None, checks: FrameChecks, *,
                 previous_sums: np.ndarray | None = None) -> tuple[str | None, np.ndarray]:
    """The live path's :func:`check_frames` for one moment, frames (cameras, H, W): the first failing
    reason (or None) and the frames' pixel sums, to hand back as ``previous_sums`` with the next
    moment. The same rules with shortcuts, because it runs on every live frame: one reduction of
    each kind over all cameras, no clipped-pixel count where no pixel reaches CLIPPED, and no
    comparison with the previous frames where their sums differ."""
    flat = frames.reshape(frames.shape[0], -1)
    n = flat.shape[1]
    sums = flat.sum(axis=1, dtype=np.uint32 if n < 2**24 else np.uint64)  # uint32: half the time, no overflow
    # Python numbers from here on: a numpy operation on an array of two cameras costs a microsecond
    # of overhead whatever it computes, and these rules would take twenty of them.
    means = [float(s) / n for s in sums.tolist()]
    highs, lows = flat.max(axis=1).tolist(), flat.min(axis=1).tolist()
    c = checks
    if any(hi - lo <= c.flat_range and c.dark_mean <= m <= c.flash_mean for hi, lo, m in zip(highs, lows, means)):
        return "corrupt", sums
    if max(means) > c.flash_mean:
        return "flash", sums
    if max(highs) >= CLIPPED and max(np.count_nonzero(flat >= CLIPPED, axis=1).tolist()) / n > c.saturated_share:
        return "saturated", sums
    if min(means) < c.dark_mean:
        return "dark", sums
    if previous is not None:
        before = previous.reshape(previous.shape[0], -1).sum(axis=1, dtype=sums.dtype) if previous_sums is None \
            else previous_sums
        same = [k for k, (a, b) in enumerate(zip(sums.tolist(), before.tolist())) if a == b]
        if same and any(np.array_equal(frames[k], previous[k]) for k in same):
            return "frozen", sums
    return None, sums


def check_take(frames: np.ndarray, checks: FrameChecks) -> np.ndarray:
    """:func:`check_frames` over a whole take (T, cameras, H, W) in time order."""
    prev = np.concatenate([frames[:1], frames[:-1]])
    reason = check_frames(frames, prev, checks)
    if len(frames):  # the first frame has no predecessor
        reason[0] = check_frames(frames[:1], None, checks)[0]
    return reason
