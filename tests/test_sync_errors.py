"""Every refusal of the flash sync (prepare/sync.py) on synthetic streams: each error names the file,
where in it (frame for a video, line for a Motive CSV), what is wrong, and the way out (--offset)."""

from __future__ import annotations

import numpy as np
import pytest

from tipsense.errors import InputError
from tipsense.prepare import sync

FPS = 30.0
RATE = 60.0
HINT = sync.OFFSET_HINT


def camera(levels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A stream whose frames are flat images of the given mean levels."""
    levels = np.asarray(levels, np.float64)
    t = np.arange(levels.size) / FPS
    thumbs = np.broadcast_to(levels[:, None, None], (levels.size, 6, 8)).astype(np.float32)
    return levels, t, thumbs


def refused_camera(levels, where="rig/cam1.mp4") -> InputError:
    lv, t, thumbs = camera(levels)
    with pytest.raises(InputError) as e:
        sync.find_camera_flash(lv, t, thumbs, 1 / FPS, where=where)
    assert e.value.path.as_posix() == where and e.value.message.endswith(HINT), str(e.value)
    return e.value


def test_a_video_too_short_for_a_flash():
    e = refused_camera([200, 200, 10, 10, 10, 10, 10])
    assert e.message == f"only 7 frames; too short to find the sync flash. {HINT}" and e.frame is None


def test_a_video_without_a_drop_that_stands_out():
    rng = np.random.default_rng(0)
    e = refused_camera(60 + rng.normal(0, 2, 90))
    assert e.message.startswith("no sync flash found: the largest drop in mean intensity (")
    assert "does not stand out from ordinary frame-to-frame change (robust sigma" in e.message
    assert e.frame is not None and 1 <= e.frame < 90 and f"at frame {e.frame})" in e.message


def test_a_video_with_two_drops_of_one_strength():
    levels = np.full(120, 20.0)
    levels[10:30] = 200.0  # the flash
    levels[70:90] = 190.0  # a second light of nearly the same strength
    e = refused_camera(levels)
    assert e.message.startswith("ambiguous sync flash: two intensity drops of similar strength, at frames 30 (180.0) "
                                "and 90 (170.0)"), e.message
    assert e.frame == 30


def test_a_flash_at_the_very_end_of_the_video():
    levels = np.full(40, 200.0)
    levels[-1] = 10.0  # the lights went off in the last frame: no dark frames after it to compare with
    e = refused_camera(levels)
    assert e.message == f"the sync flash is at the very edge of the video. {HINT}" and e.frame == 38


def refused_mocap(tip_untracked, where="rig/take.csv", line_of=None) -> InputError:
    t = np.arange(len(tip_untracked)) / RATE
    with pytest.raises(InputError) as e:
        sync.find_mocap_flash(t, np.asarray(tip_untracked, bool), None, where=where, line_of=line_of)
    assert e.value.path.as_posix() == where and e.value.message.endswith(HINT), str(e.value)
    return e.value


def header_line(sample: int) -> int:
    return sample + 8  # seven header rows in a Motive export, then 1-based lines


def test_a_blackout_too_short_for_a_flash_names_its_line():
    tip = np.zeros(600, bool)
    tip[40:45] = True  # 5 samples: 83 ms, an ordinary dropout
    e = refused_mocap(tip, line_of=header_line)
    assert e.message == (f"no sync flash found: the longest tracking blackout near the start lasts only 5 samples "
                         f"(0.083 s < {sync.MIN_BLACKOUT_S} s). {HINT}")
    assert e.line == header_line(40) and str(e).startswith(f"rig/take.csv:{header_line(40)}: ")


def test_two_blackouts_of_one_length_are_ambiguous():
    tip = np.zeros(900, bool)
    tip[60:90] = True
    tip[300:325] = True
    e = refused_mocap(tip, line_of=header_line)
    assert e.message.startswith("ambiguous sync flash: two tracking blackouts of similar length near the start "
                                "(30 samples from t=1.000 s and 25 samples from t=5.000 s)"), e.message
    assert e.line == header_line(60)


def test_the_cameras_flash_length_tells_the_flash_from_an_occlusion_as_long():
    """Two runs too alike in length (30 and 25 samples): the one as long as the cameras saw the flash
    is the flash when only one is; when neither or both are, it stays a refusal."""
    tip = np.zeros(900, bool)
    tip[60:90] = True  # 0.5 s: the flash
    tip[300:325] = True  # 0.42 s: an occlusion
    t = np.arange(tip.size) / RATE
    found = sync.find_mocap_flash(t, tip, None, where="rig/take.csv", flash_s=(0.48, 0.53))
    assert found.run == (60, 90) and found.ratio == float("inf")
    found = sync.find_mocap_flash(t, tip, None, where="rig/take.csv", flash_s=(0.40, 0.43))
    assert found.run == (300, 325)  # the shorter run, because it is the one that lasts as long
    for flash_s in ((0.8, 0.9), (0.40, 0.53)):  # neither lasts as long, or both do
        with pytest.raises(InputError, match="ambiguous sync flash: two tracking blackouts"):
            sync.find_mocap_flash(t, tip, None, where="rig/take.csv", flash_s=flash_s)


def test_a_blackout_that_lasts_to_the_end_of_the_take():
    tip = np.zeros(300, bool)
    tip[200:] = True
    e = refused_mocap(tip)
    assert e.message == f"the tracking blackout lasts to the end of the take; no sync flash end. {HINT}"


def test_a_take_never_untracked_near_its_start():
    tip = np.zeros(3000, bool)
    tip[2900:2950] = True  # a blackout, but far past the start (the flash opens a take)
    e = refused_mocap(tip)
    assert e.message == f"no sync flash found: the tip is never untracked near the start (no tracking blackout). {HINT}"
