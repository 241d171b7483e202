"""The motion refinement of the clock offset on takes from a recorder that shares nothing with the
twin (tests/independent_recorder.py): within 2 ms on each of three takes, with honest bounds, and the
flash alone where the take barely moves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from independent_recorder import record_take, tip_path
from sync_helpers import measure_offset
from tipsense.commands import app
from tipsense.io.motive import read_motive
from tipsense.io.video import open_video
from tipsense.prepare import motion_sync

# Three takes, the recorder's first three seeds, with host clocks far from the mocap's.
TAKES = [(1, 4821.3172), (2, 12.0457), (3, 973.2871)]


def _measure(take):
    return measure_offset(open_video(take.folder / "cam0.mp4").frames(), take.exposure_s, read_motive(take.folder / "mocap.csv"))


@pytest.fixture(scope="module")
def independent_takes(tmp_path_factory):
    root = tmp_path_factory.mktemp("independent")
    return [record_take(root / f"take{seed}", seed=seed, offset_s=offset, seconds=30.0) for seed, offset in TAKES]


def test_offset_within_2ms_on_three_independent_takes(independent_takes):
    for take in independent_takes:
        res = _measure(take)
        err_ms = 1000 * (res.offset_s - take.offset_s)
        assert res.method == "motion", res.reason
        assert abs(err_ms) < 2.0, f"{take.folder.name}: {err_ms:+.2f} ms"
        assert res.bounds_s[0] <= take.offset_s <= res.bounds_s[1]  # its bounds hold the truth
        assert res.uncertainty_s < 0.0015 and res.peak_correlation > 0.9
        # ... and it beats the flash it started from by far: the flash's window is 20-40 ms wide
        assert res.uncertainty_s < 0.2 * (res.bounds_s[1] - res.bounds_s[0]) + 0.0015


def test_prepare_itself_finds_the_offset_of_each_independent_take(independent_takes, tmp_path):
    """`tipsense prepare` on the three takes: each offset within 2 ms, from the motion refinement, its
    bounds holding the truth in meta/info.json's sync results."""
    out = tmp_path / "ds"
    res = CliRunner().invoke(app, ["prepare", *(str(t.folder) for t in independent_takes), "--out", str(out),
                                   "--size", "32x32", "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads((out / "meta" / "info.json").read_text())
    for take in independent_takes:
        sync = info["sessions"][take.folder.name]["sync"]
        err_ms = 1000 * (sync["mocap_to_host_s"] - take.offset_s)
        assert abs(err_ms) < 2.0, f"{take.folder.name}: {err_ms:+.2f} ms ({sync['method']})"
        assert sync["method"] == "flash+motion" and sync["motion"]["method"] == "motion"
        assert sync["offset_bounds_s"][0] <= take.offset_s <= sync["offset_bounds_s"][1]
        assert sync["truth_error_ms"] == pytest.approx(err_ms)


def test_a_take_that_barely_moves_keeps_the_flash_and_says_so(tmp_path):
    take = record_take(tmp_path / "still", seed=4, offset_s=250.05, seconds=20.0, motion_scale=0.004)
    res = CliRunner().invoke(app, ["prepare", str(take.folder), "--out", str(tmp_path / "ds"), "--size", "32x32", "--no-progress"])
    assert res.exit_code == 0, res.output
    sync = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())["sessions"]["still"]["sync"]
    assert sync["motion"]["method"] == "flash" and "hardly explains" in sync["motion"]["reason"]  # in info.json, with why
    assert sync["method"] != "flash+motion"
    assert sync["offset_bounds_s"][0] <= take.offset_s <= sync["offset_bounds_s"][1]  # the flash's bounds, honestly wide
    assert sync["offset_bounds_s"][1] - sync["offset_bounds_s"][0] > 0.02
    res = _measure(take)
    assert res.method == "flash"
    assert res.offset_s == res.flash_offset_s
    assert res.bounds_s[0] <= take.offset_s <= res.bounds_s[1]  # the flash's bounds, reported as they are
    assert res.uncertainty_s == pytest.approx((res.bounds_s[1] - res.bounds_s[0]) / 2 / np.sqrt(3))
    assert "hardly explains" in res.reason or "disagree" in res.reason or "flat" in res.reason
    assert res.as_dict()["method"] == "flash"


def test_a_known_shift_of_a_synthetic_signal_is_recovered_and_noise_is_refused():
    """The estimator alone, on signals made without pictures: image change = the tip's displacement
    between exposures, seen through a saturating response; then change that has nothing to do with it."""
    path = tip_path(seed=11)
    rng = np.random.default_rng(0)
    offset, exposure = 37.25, 0.008
    frames_t = offset + 0.5 + np.arange(900) / 30.0
    centre = frames_t + exposure / 2
    disp = np.linalg.norm(np.diff(path(centre - offset - 0.5), axis=0), axis=1)
    change = np.column_stack([np.tanh(disp / 1.5), disp]) + rng.normal(0, 0.01, (disp.size, 2))
    mocap_t = np.arange(int(32 * 60)) / 60.0
    tip = path(mocap_t - 0.5) + rng.normal(0, 0.08, (mocap_t.size, 3))
    tip[rng.random(mocap_t.size) < 0.02] = np.nan  # dropouts
    bounds = (offset - 0.012, offset + 0.017)
    res = motion_sync.motion_offset([motion_sync.CameraMotion(frames_t, change, exposure)], mocap_t, tip,
                                    flash_offset_s=sum(bounds) / 2, flash_bounds_s=bounds)
    assert res.method == "motion" and abs(res.offset_s - offset) < 0.0005
    unrelated = motion_sync.CameraMotion(frames_t, rng.random((disp.size, 2)), exposure)
    res = motion_sync.motion_offset([unrelated], mocap_t, tip, flash_offset_s=sum(bounds) / 2, flash_bounds_s=bounds)
    assert res.method == "flash" and res.offset_s == sum(bounds) / 2


def test_image_change_scales_and_grey_small():
    rgb = np.zeros((120, 160, 3), dtype=np.uint8)
    rgb[:, 80:] = 200
    g = motion_sync.grey_small(rgb, 2)
    assert g.shape == (60, 80) and g[0, 0] == 0 and g[0, -1] == pytest.approx(200)
    # any frame: each block's mean over its pixels and channels (the edge that fills no block dropped)
    noisy = np.random.default_rng(0).integers(0, 256, (361, 482, 3), dtype=np.uint8)
    for factor in (1, 3, 7, 30):
        h, w = 361 // factor * factor, 482 // factor * factor
        blocks = noisy[:h, :w].astype(np.float64).reshape(h // factor, factor, w // factor, factor, 3).mean(axis=(1, 3, 4))
        np.testing.assert_allclose(motion_sync.grey_small(noisy, factor), blocks, rtol=0, atol=1e-4)
        np.testing.assert_allclose(motion_sync.grey_small(noisy[..., 0], factor),
                                   noisy[:h, :w, 0].astype(np.float64).reshape(h // factor, factor, w // factor,
                                                                               factor).mean(axis=(1, 3)), atol=1e-4)
    np.testing.assert_allclose(motion_sync.grey_small(noisy / 255.0, 7), motion_sync.grey_small(noisy, 7) / 255.0,
                               atol=1e-6)  # frames in [0, 1] average alike
    frames = np.stack([g, np.roll(g, 2, axis=1), np.roll(g, 2, axis=1)])
    ch = motion_sync.image_change(frames)
    assert ch.shape == (2, motion_sync.CHANGE_SCALES)
    assert np.all(ch[0] > 0) and np.all(ch[1] == 0)  # a still pair changes nothing at any scale
