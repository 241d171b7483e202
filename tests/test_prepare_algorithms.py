"""Sync, cleaning and resampling on synthetic arrays with known answers (no video, no simulator)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tipsense.errors import InputError
from tipsense.prepare import clean, refine, sync

FPS = 30.0


def _camera_stream(t_on, t_off, *, n=120, exposure=1 / FPS, flash_gain=3.0, seed=0, shape=(30, 40), readout=0.0):
    """Frames of a textured scene as a camera encodes them (gamma 2.2, clipping at 255); the
    flash adds light while it is on, enough to saturate many pixels but not all. ``readout``: a
    rolling shutter's delay from the first row's exposure to the last's."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS + 0.0123
    scene = rng.uniform(0.01, 0.12, size=shape)  # linear light, 1.0 = clipping
    flash = scene * flash_gain + 0.02
    thumbs = np.empty((n, *shape), dtype=np.float32)
    row_delay = readout * np.arange(shape[0])[:, None] / shape[0]
    for i, ti in enumerate(t):
        start = ti + row_delay
        lit = np.clip((np.minimum(start + exposure, t_off) - np.maximum(start, t_on)) / exposure, 0, 1)
        img = 255 * np.clip(scene + lit * flash, 0, 1) ** (1 / 2.2) + rng.normal(0, 0.5, size=shape)
        thumbs[i] = np.clip(img, 0, 255)
    return t, thumbs.mean(axis=(1, 2)), thumbs


@pytest.mark.parametrize("t_off", [1.5001, 1.5123 + 0.4 / FPS, 1.5123 + 0.93 / FPS, 1.5123 + 0.02 / FPS])
def test_camera_flash_end_found_below_one_frame_period(t_off):
    t, levels, thumbs = _camera_stream(0.6, t_off)
    f = sync.find_camera_flash(levels, t, thumbs, 1 / FPS, where="cam0.mp4")
    assert abs(f.off_s - t_off) < 0.002  # 1/16 of a frame period
    assert f.on_s <= 0.6 < f.on_s + 1 / FPS  # the first frame that saw the light
    assert f.drop_ratio > 10


@pytest.mark.parametrize("t_off", [1.5123 + 0.1 / FPS, 1.5123 + 0.5 / FPS, 1.5123 + 0.9 / FPS])
def test_rolling_shutter_flash_end_found_from_its_bands(t_off):
    # The Pi camera's 23 ms readout with a 20 ms exposure: the flash goes off row by row over two
    # or three frames. Read as one exposure per frame the edge lands up to half a readout off;
    # read band by band, each band's rows at their own delay, within the global shutter's bar.
    readout, exposure = 0.023, 0.020
    t, levels, thumbs = _camera_stream(0.6, t_off, exposure=exposure, readout=readout)
    f = sync.find_camera_flash(levels, t, thumbs, exposure, where="cam0.mp4", readout_s=readout)
    assert abs(f.off_s - t_off) < 0.002
    assert f.off_lo_s <= t_off <= f.off_hi_s
    assert f.on_lo_s <= 0.6 <= f.on_hi_s
    blind = sync.find_camera_flash(levels, t, thumbs, exposure, where="cam0.mp4")
    assert abs(blind.off_s - t_off) > abs(f.off_s - t_off)


def test_short_exposure_edge_between_frames_gives_midpoint():
    # Exposure 10 ms: an off time in the 23 ms dark interval between exposures is only known to
    # lie there; we take its middle.
    exposure = 0.010
    t, levels, thumbs = _camera_stream(0.6, 1.5123 + 0.6 / FPS, exposure=exposure)
    f = sync.find_camera_flash(levels, t, thumbs, exposure, where="cam0.mp4")
    k = np.searchsorted(t, 1.5123 + 0.6 / FPS) - 1
    assert abs(f.off_s - 0.5 * (t[k] + exposure + t[k + 1])) < 0.001


def test_no_flash_is_a_clear_error():
    rng = np.random.default_rng(1)
    t = np.arange(100) / FPS
    thumbs = (60 + rng.normal(0, 1, size=(100, 20, 20))).astype(np.float32)
    with pytest.raises(InputError, match="no sync flash found.*--offset"):
        sync.find_camera_flash(thumbs.mean(axis=(1, 2)), t, thumbs, 1 / FPS, where="cam0.mp4")


def test_two_similar_flashes_is_ambiguous():
    t, levels, thumbs = _camera_stream(0.5, 1.0, n=150)
    _, l2, th2 = _camera_stream(3.0, 3.5, n=150)
    # Splice a second flash of the same strength into the later part.
    thumbs = np.concatenate([thumbs[:90], th2[90:]])
    levels = thumbs.mean(axis=(1, 2))
    with pytest.raises(InputError, match="ambiguous sync flash.*--offset"):
        sync.find_camera_flash(levels, t, thumbs, 1 / FPS, where="cam0.mp4")


def test_mocap_blackout_end_and_base_tightens_it():
    t = np.arange(600) / 60.0
    tip = np.zeros(600, dtype=bool)
    tip[50:120] = True  # blackout
    tip[300:304] = True  # an ordinary gap
    tip[120] = True  # the tip stays lost one sample longer by chance
    base = np.zeros(600, dtype=bool)
    base[50:120] = True
    f = sync.find_mocap_flash(t, tip, None, where="mocap.csv")
    assert f.first_tracked_s == pytest.approx(t[121]) and f.last_untracked_s == pytest.approx(t[120])
    f = sync.find_mocap_flash(t, tip, base, where="mocap.csv")
    assert f.first_tracked_s == pytest.approx(t[120]) and f.off_s == pytest.approx(0.5 * (t[119] + t[120]))
    assert f.ratio > 10


def test_mocap_without_blackout_is_an_error():
    t = np.arange(600) / 60.0
    tip = np.zeros(600, dtype=bool)
    tip[[10, 200, 201]] = True
    with pytest.raises(InputError, match="no sync flash found"):
        sync.find_mocap_flash(t, tip, None, where="mocap.csv")


def test_refinement_pulls_a_wrong_flash_offset_close_to_the_truth():
    # Images are an instantaneous nonlinear function of the pose; the flash estimate is 7 ms off.
    rng = np.random.default_rng(3)
    true_offset = 2.3456
    t_m = np.arange(0, 20, 1 / 60)
    pos = np.stack([30 * np.sin(1.7 * t_m) + 5 * np.sin(5.1 * t_m), 2 * np.sin(0.9 * t_m), 100 - 0.1 * (30 * np.sin(1.7 * t_m)) ** 2 / 30], axis=1)
    tip = pos + rng.normal(0, 0.05, size=pos.shape)
    t_host = np.arange(1.0, 21.0, 1 / FPS) + true_offset - 1.0
    t_host = t_host[(t_host - true_offset > 0.1) & (t_host - true_offset < 19.9)]
    p_frame = np.stack([np.interp(t_host - true_offset, t_m, pos[:, c]) for c in range(3)], axis=1)
    basis = rng.normal(size=(6, 400))
    img = np.tanh(np.stack([p_frame[:, 0] / 20, p_frame[:, 1], (p_frame[:, 0] / 20) ** 2, p_frame[:, 2] / 50, np.sin(p_frame[:, 0] / 10), p_frame[:, 0] * p_frame[:, 1] / 40], axis=1) @ basis)
    img += rng.normal(0, 0.01, size=img.shape)
    feats = refine.image_features(img)
    ref = refine.refine_offset([t_host], [feats], t_m, tip, true_offset + 0.007, window_s=1 / 60)
    assert ref is not None
    assert abs(ref.offset_s - true_offset) < 0.003  # from 7 ms off to within 3 ms
    assert ref.sharpness > 0.1
    # A window that does not contain the truth: the residual keeps falling toward one end, which
    # is no minimum; the refinement must say so (sharpness 0) rather than pick the window's edge.
    outside = refine.refine_offset([t_host], [feats], t_m, tip, true_offset + 0.030, window_s=0.010)
    assert outside is not None and outside.sharpness == 0.0


def test_fill_single_gaps_only():
    n = 20
    pos = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)
    rot = Rotation.from_euler("z", np.linspace(0, 38, n)[:, None], degrees=True)
    quat = rot.as_quat()
    pos[5] = np.nan
    quat[5] = np.nan
    pos[10:12] = np.nan
    quat[10:12] = np.nan
    p, q, filled = clean.fill_single_gaps(pos, quat)
    assert filled == 1
    assert p[5, 0] == pytest.approx(5.0)
    assert np.degrees(Rotation.from_quat(q[5]).as_euler("xyz")[2]) == pytest.approx(10.0, abs=1e-6)
    assert np.isnan(p[10:12]).all() and np.isnan(q[10:12]).all()


def test_base_frame_static_and_moving():
    rng = np.random.default_rng(0)
    n = 500
    r_base = Rotation.from_euler("xyz", [10, -20, 35], degrees=True)
    p_base = np.array([100.0, -50.0, 800.0])
    tip_B = np.stack([np.linspace(-20, 20, n), np.zeros(n), np.full(n, 100.0)], axis=1)
    tip_booth = r_base.apply(tip_B) + p_base
    tip_q = (r_base * Rotation.from_euler("y", np.linspace(-30, 30, n)[:, None], degrees=True)).as_quat()
    bp = p_base + rng.normal(0, 0.1, size=(n, 3))
    bq = (r_base * Rotation.from_rotvec(rng.normal(0, np.radians(0.05), size=(n, 3)))).as_quat()
    base = clean.base_pose_from_body(bp, bq)
    assert base.static
    p, q = clean.to_base_frame(tip_booth, tip_q, base)
    assert np.abs(p - tip_B).max() < 0.1
    angles = Rotation.from_quat(q).as_euler("yxz", degrees=True)[:, 0]
    assert np.abs(angles - np.linspace(-30, 30, n)).max() < 0.1
    # A base that moves is used per sample.
    drift = np.stack([np.linspace(0, 20, n), np.zeros(n), np.zeros(n)], axis=1)
    moving = clean.base_pose_from_body(p_base + drift, np.tile(r_base.as_quat(), (n, 1)))
    assert not moving.static
    p2, _ = clean.to_base_frame(r_base.apply(tip_B) + p_base + drift, tip_q, moving, np.tile(r_base.as_quat(), (n, 1)))
    assert np.abs(p2 - tip_B).max() < 1e-9


def test_smoothing_never_crosses_gaps_and_resampling_marks_them():
    t = np.arange(300) / 60.0
    pos = np.stack([10 * np.sin(t), np.zeros_like(t), np.zeros_like(t)], axis=1)
    quat = np.tile([0, 0, 0, 1.0], (300, 1))
    pos[100:110] = np.nan  # a long gap
    quat[100:110] = np.nan
    pos[100:110, 0] = np.nan
    segs = clean.smooth_segments(t, pos, quat)
    assert len(segs) == 2
    assert segs[0].t_end == pytest.approx(t[99]) and segs[1].t_start == pytest.approx(t[110])
    assert segs[0].t[-1] == pytest.approx(t[99])  # the edge sample is kept
    frames = np.arange(0.01, 4.9, 1 / 30)
    p, q, inside = clean.resample(frames, segs)
    in_gap = (frames > t[99]) & (frames < t[110])
    assert (~inside == in_gap).all()
    truth = 10 * np.sin(frames[inside])
    assert np.abs(p[inside, 0] - truth).max() < 0.05  # smoothing + 30 Hz interpolation bias is tiny
    assert clean.nearest_distance(frames[inside], segs).max() <= 1 / 60 + 1e-9


def test_smoothing_is_the_three_tap_gaussian():
    t = np.arange(11) / 60.0
    pos = np.zeros((11, 3))
    pos[5, 0] = 1.0
    segs = clean.smooth_segments(t, pos, np.tile([0, 0, 0, 1.0], (11, 1)), factor=1)
    x = segs[0].p[:, 0]
    assert np.count_nonzero(x > 1e-12) == 3
    assert x[4] == pytest.approx(x[6]) and x.sum() == pytest.approx(1.0)


def test_base_jitter_is_not_movement_but_a_bump_is():
    """A fixed base seen through a booth's orientation jitter (0.2 deg per axis, the twin's worst)
    is still averaged into one pose, so its jitter never reaches the labels; a base bumped by 1 mm
    halfway through the take is used per sample."""
    rng = np.random.default_rng(1)
    n = 1200  # 20 s at 60 Hz
    r_base = Rotation.from_euler("xyz", [5, 10, -30], degrees=True)
    p_base = np.array([0.0, 20.0, 900.0])
    bq = (r_base * Rotation.from_rotvec(rng.normal(0, np.radians(0.2), size=(n, 3)))).as_quat()
    bp = p_base + rng.normal(0, 0.12, size=(n, 3))
    base = clean.base_pose_from_body(bp, bq)
    assert base.static, (base.spread_mm, base.spread_deg)
    assert np.degrees((base.rot.inv() * r_base).magnitude()) < 0.05
    bumped = bp.copy()
    bumped[n // 2:, 0] += 1.0
    assert not clean.base_pose_from_body(bumped, bq).static


def test_resampled_labels_follow_a_quick_push():
    # A hand push: the tip moves 10 mm out and back within 0.3 s (a raised cosine), recorded at
    # 60 Hz. After the seed's smoothing and subsampling by 2 the kept samples are 33 ms apart; a
    # straight line between them cuts the push's corners by up to 0.44 mm, the cubic does not.
    def push(x):
        ph = np.clip((x - 1.0) / 0.3, 0, 1)
        return 10 * (0.5 - 0.5 * np.cos(2 * np.pi * ph))

    t = np.arange(0, 3, 1 / 60)
    pos = np.stack([push(t), np.zeros_like(t), np.full_like(t, 100.0)], axis=1)
    segs = clean.smooth_segments(t, pos, np.tile([0, 0, 0, 1.0], (t.size, 1)))
    frames = np.arange(0.5, 2.5, 1 / 30) + 0.0123  # camera frames at their own phase
    p, _, inside = clean.resample(frames, segs)
    assert inside.all()
    assert np.abs(p[:, 0] - push(frames)).max() < 0.25  # what is left is the 3-tap smoothing
