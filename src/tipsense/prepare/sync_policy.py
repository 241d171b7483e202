"""How prepare settles a session's clock offset: the flash found in the cameras and in the mocap on
their own, checked to be one event, then refined inside what the flash edges allow (image motion
against the tip's motion where that is confident, else pose against images, else the flash alone);
a clear refusal naming the files when they disagree."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import motion_sync, refine, sync
from .decode import Stream
from .sessions import LoadedSession


def sync_session(ls: LoadedSession, streams: dict[str, Stream], tip_B: np.ndarray, offset: float | None,
          min_confidence: float = sync.DEFAULT_MIN_CONFIDENCE) -> dict:
    """Clock offset per session: the flash found in the cameras and in the mocap on their own,
    checked to be one event, then refined inside what its edges allow (:func:`choose_refinement`);
    the result holds the offset, the method, ``offset_bounds_s`` and ``uncertainty_s`` (the motion
    refinement's jackknife standard error, else half the flash window), and the motion refinement's own summary under ``motion``.

    Refuses to guess: a flash missing from a stream, two candidates of similar strength (below
    ``min_confidence``) or streams that disagree stop with an InputError naming the take, what
    each stream holds and the --offset hint. A given ``offset`` skips all of it.
    """
    mfile = str(ls.session.mocap_file)
    t_m = ls.tip["t"].to_numpy()
    tip_untracked = ~np.isfinite(ls.tip[["x", "y", "z"]].to_numpy()).all(axis=1)
    base_untracked = None if ls.base is None else ~np.isfinite(ls.base[["x", "y", "z"]].to_numpy()).all(axis=1)
    rate = 1.0 / float(np.median(np.diff(t_m)))
    cam_flash: dict[str, sync.CameraFlash] = {}
    mocap_flash = None
    errors = []
    for cam, st in streams.items():
        try:
            cam_flash[cam] = sync.find_camera_flash(st.levels, st.t, st.thumbs, st.exposure_s, where=str(ls.session.cameras[cam].video),
                                                    min_ratio=sync.ratio_for_confidence(min_confidence),
                                                    readout_s=st.readout_s)
        except InputError as e:
            errors.append(e)
    # how long the cameras saw the flash (from their edges' bounds): tells the flash's blackout from
    # an occlusion of similar length
    flash_s = None if errors or not cam_flash else sync.camera_flash_length(list(cam_flash.values()))
    try:
        mocap_flash = sync.find_mocap_flash(t_m, tip_untracked, base_untracked, where=mfile,
                                            min_ratio=sync.ratio_for_confidence(min_confidence), flash_s=flash_s)
    except InputError as e:
        errors.append(e)
    result: dict = {
        "camera_flash_off_s": {c: f.off_s for c, f in cam_flash.items()},
        "camera_flash_on_s": {c: f.on_s for c, f in cam_flash.items()},
        "camera_flash_on_bounds_s": {c: [f.on_lo_s, f.on_hi_s] for c, f in cam_flash.items()},
        "camera_flash_off_bounds_s": {c: [f.off_lo_s, f.off_hi_s] for c, f in cam_flash.items()},
        "flash_drop_ratio": {c: f.drop_ratio for c, f in cam_flash.items()},
        "mocap_flash_off_s": None if mocap_flash is None else mocap_flash.off_s,
        "mocap_blackout_s": None if mocap_flash is None else [mocap_flash.start_s, mocap_flash.first_tracked_s],
        "mocap_blackout_ratio": None if mocap_flash is None else mocap_flash.ratio,
        "mocap_rate_hz": rate,
    }
    lit = {c: f.lit for c, f in cam_flash.items()}
    if offset is not None:
        result.update(mocap_to_host_s=float(offset), method="given", confidence=1.0)
        return result, lit
    if errors:
        raise _sync_refusal(ls, errors[0], cam_flash, mocap_flash, min_confidence)
    period = float(np.median([1.0 / st.fps for st in streams.values()]))
    problems = sync.flash_disagreements(
        cam_flash, mocap_flash,
        video_span_s=(min(float(st.t[0]) for st in streams.values()), max(float(st.t[-1]) for st in streams.values())),
        mocap_span_s=(float(t_m[0]), float(t_m[-1])),
        frame_period_s=period, mocap_period_s=1.0 / rate,
    )
    if problems:
        raise InputError(
            mfile,
            f"take {ls.id}: the cameras' flash and the mocap's blackout are not the same event: {'; '.join(problems)}. "
            f"Found {sync.describe_flash(cam_flash, mocap_flash)}. {sync.OFFSET_HINT}",
        )
    confidence = sync.identification_confidence(list(cam_flash.values()), mocap_flash)
    result.update(confidence=confidence, min_confidence=float(min_confidence))
    # Both cameras share the host clock and see the same flash; the mocap brackets both edges.
    off_lo, off_hi, edges = sync.flash_offset_bounds(list(cam_flash.values()), mocap_flash)
    flash_offset = 0.5 * (off_lo + off_hi)
    result["flash_offset_s"] = flash_offset
    result["flash_offset_bounds_s"] = [off_lo, off_hi]
    result["flash_edges"] = edges
    result["camera_flash_method"] = {c: f.method for c, f in cam_flash.items()}
    half = 0.5 * (off_hi - off_lo)
    motion = motion_sync.motion_offset(_motion_cameras(streams, cam_flash), t_m, tip_B,
                                       flash_offset_s=flash_offset, flash_bounds_s=(off_lo, off_hi))
    result["motion"] = motion.as_dict()
    ref = _pose_image_refinement(streams, cam_flash, t_m, tip_B, flash_offset, window=half + 0.001)
    if ref is not None:
        ref.offset_s = float(np.clip(ref.offset_s, off_lo, off_hi))
        result.update(refine_shift_s=ref.offset_s - flash_offset, refine_sharpness=ref.sharpness, refine_frames=ref.n_frames)
    else:
        result["refine_sharpness"] = None
    choice = choose_refinement(motion, ref)
    if choice == "motion":
        result.update(mocap_to_host_s=motion.offset_s, method="flash+motion", offset_bounds_s=list(motion.bounds_s),
                      uncertainty_s=motion.uncertainty_s)
    elif choice == "refine":
        # The pose/image refinement has no error estimate of its own: the flash's window bounds it.
        result.update(mocap_to_host_s=ref.offset_s, method="flash+refine", offset_bounds_s=[off_lo, off_hi], uncertainty_s=half)
    else:
        # Neither refinement found a clear minimum (too little motion, or a residual still falling
        # at one end): the flash estimate stands, good to +-half its window. Taking the end the
        # residual falls toward was tried and rejected: on loaded takes (payload, push) the residual
        # can slope the wrong way, and the window's middle bounds the error by half its width.
        result.update(mocap_to_host_s=flash_offset, method="flash", offset_bounds_s=[off_lo, off_hi], uncertainty_s=half)
    return result, lit


# The pose/image refinement's sharpness ((residual at the window's edge - minimum) / minimum):
# above MIN_REFINE_SHARPNESS it has a minimum inside the flash window at all; from
# TRUSTED_REFINE_SHARPNESS on (the edge at 3x the minimum) it beats the motion refinement. On the
# twin's takes the pose/image minimum is that clear and right while the motion correlation, though
# confident, is pulled off by the tube's own dynamics; on the independent recorder's takes the
# pose/image minimum is shallow and biased while the motion correlation holds
# (benchmarks/sync_accuracy.py and benchmarks/motion_sync_accuracy.py print both per take).
MIN_REFINE_SHARPNESS = 0.02
TRUSTED_REFINE_SHARPNESS = 2.0


def _motion_cameras(streams: dict[str, Stream], cam_flash: dict) -> list[motion_sync.CameraMotion]:
    """Each camera's image change between consecutive frames, without the pairs the flash lights
    (their change is the light's, not the tip's)."""
    out = []
    for cam, st in streams.items():
        f = cam_flash[cam]
        usable = ~(f.lit[:-1] | f.lit[1:])
        usable[max(0, f.drop_frame - 2) : f.drop_frame + 3] = False
        out.append(motion_sync.CameraMotion(st.t, motion_sync.image_change(st.small), st.exposure_s, usable,
                                            readout_s=st.readout_s))
    return out


def _pose_image_refinement(streams: dict[str, Stream], cam_flash: dict, t_m, tip_B, flash_offset: float, *, window: float):
    """The pose/image refinement (tipsense.prepare.refine) inside what the flash edges allow (plus
    camera timestamp jitter): it is biased by a few ms (images are not a function of the tip pose
    alone, and the codec's skipped blocks make them lag), so it may choose within the flash window
    but never overrule it. None without enough unlit frames."""
    feats, times = [], []
    for cam, st in streams.items():
        f = cam_flash[cam]
        usable = ~f.lit
        usable[max(0, f.drop_frame - 1) : f.drop_frame + 3] = False
        if usable.sum() < 30:
            continue
        feats.append(refine.image_features(refine.undo_held_pixels(st.t, st.thumbs)[usable]))
        times.append(motion_sync.picture_time(st.t[usable], st.exposure_s, st.readout_s))
    return refine.refine_offset(times, feats, t_m, tip_B, flash_offset, window_s=window) if feats else None


def choose_refinement(motion: motion_sync.MotionSync, ref) -> str:
    """Which estimate a take's offset comes from: "motion", "refine" or "flash", each by its own
    confidence: the pose/image refinement where its minimum is very clear; else the motion
    correlation where it is confident (it assumes only that the pictures change when the tip
    moves, so it holds on any rig's pictures; it reports why not otherwise); else the pose/image
    refinement where it has a minimum at all; else the flash alone.
    """
    sharpness = -np.inf if ref is None else ref.sharpness
    if sharpness >= TRUSTED_REFINE_SHARPNESS:
        return "refine"
    if motion.method == "motion":
        return "motion"
    if sharpness > MIN_REFINE_SHARPNESS:
        return "refine"
    return "flash"


def _sync_refusal(ls: LoadedSession, err: InputError, cam_flash, mocap_flash, min_confidence: float) -> InputError:
    """The finder's error, said for the take: what each stream holds, and what the user can do."""
    msg = err.message.replace(sync.OFFSET_HINT, "").strip().rstrip(".")
    hint = sync.OFFSET_HINT
    if "ambiguous" in msg:
        hint += f", or accept the stronger candidate with --min-sync-confidence below {min_confidence:g}"
    found = sync.describe_flash(cam_flash, mocap_flash)
    return InputError(err.path, f"take {ls.id}: {msg}. Found {found}. {hint}", line=err.line, column=err.column, frame=err.frame)


def truth_error_ms(ls: LoadedSession, offset_s: float) -> float | None:
    """The offset's error against the simulator's truth/ (ms), for the report only: the sync
    itself never reads truth/ (a real session has none)."""
    path = Path(ls.session.path) / "truth" / "truth.json"
    if not path.is_file():
        return None
    try:
        true = float(json.loads(path.read_text(encoding="utf-8"))["mocap_to_host_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None  # not a simulator's truth file; nothing to compare with
    return 1000.0 * (offset_s - true)
