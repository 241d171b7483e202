"""The twin's "unfamiliar conditions" knob: look overrides for every take (simulate_study(look=...),
tipsense simulate --ambient/--wear), recorded in study.json and visible in the frames."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from tipsense.cli import app
from tipsense.errors import TipsenseError
from tipsense.io.video import VideoReader
from tipsense.sim.study import simulate_study

TINY = ["--trajectories", "1", "--seconds", "2", "--size", "64x48", "--conditions", "free"]


def _simulate(out, *extra):
    result = CliRunner().invoke(app, ["simulate", "--out", str(out), "--seed", "5", *TINY, *extra])
    assert result.exit_code == 0, result.output
    return json.loads((out / "study.json").read_text())


def _mean_luma_outside_flash(session):
    """Mean pixel value of cam0's frames that the sync flash does not touch (the flash saturates both)."""
    flash = json.loads((session / "truth" / "truth.json").read_text())["flash"]
    values = [rgb.mean() for _, t, rgb in VideoReader(session / "cam0.mp4")
              if not flash["on_host_s"] - 0.05 <= t <= flash["off_host_s"] + 0.05]
    assert len(values) > 30
    return float(np.mean(values))


def test_brighter_room_and_wear_are_recorded_and_change_only_the_look(tmp_path):
    plain = _simulate(tmp_path / "plain")
    bright = _simulate(tmp_path / "bright", "--ambient", "4", "--wear", "1")
    assert plain["look_overrides"] == {}
    assert bright["look_overrides"] == {"ambient": 4.0, "wear": 1.0}

    truth = json.loads((tmp_path / "bright" / "s000" / "truth" / "truth.json").read_text())
    assert truth["session"]["look"]["ambient"] == 4.0
    assert truth["session"]["look"]["wear"] == 1.0 and truth["session"]["wear"] == 1.0  # look and mechanics agree
    plain_truth = json.loads((tmp_path / "plain" / "s000" / "truth" / "truth.json").read_text())
    assert plain_truth["session"]["look"]["ambient"] <= 1.2
    # same seed, same draws: the flash and the camera timing do not move with the look
    assert truth["flash"] == plain_truth["flash"]

    lit = _mean_luma_outside_flash(tmp_path / "bright" / "s000")
    dim = _mean_luma_outside_flash(tmp_path / "plain" / "s000")
    assert lit > dim + 20, (lit, dim)


def test_led_power_override_through_the_api_darkens_the_frames(tmp_path):
    kw = dict(trajectories=1, seconds=2.0, seed=5, size=(64, 48), progress=False, conditions=("free",))
    simulate_study(tmp_path / "plain", **kw)
    simulate_study(tmp_path / "dim", look={"led_power": 0.2, "ambient": 0.0}, **kw)
    assert _mean_luma_outside_flash(tmp_path / "dim" / "s000") < _mean_luma_outside_flash(tmp_path / "plain" / "s000") - 10


@pytest.mark.parametrize("look, message", [
    ({"brightness": 2.0}, "'brightness': unknown"),
    ({"ambient": "bright"}, "'ambient': 'bright' is not a finite number"),
    ({"wear": True}, "'wear': True is not a finite number"),
    ({"wear": 1.5}, "'wear': 1.5 is outside"),
    ({"ambient": float("nan")}, "'ambient'"),
])
def test_bad_overrides_name_the_key_and_write_nothing(tmp_path, look, message):
    with pytest.raises(TipsenseError, match=message):
        simulate_study(tmp_path / "out", trajectories=1, seconds=2.0, size=(64, 48), progress=False, look=look)
    assert not (tmp_path / "out").exists()


def test_cli_rejects_an_out_of_range_wear_in_one_line(tmp_path):
    result = CliRunner().invoke(app, ["simulate", "--out", str(tmp_path / "out"), *TINY, "--wear", "2"])
    assert result.exit_code != 0
    assert "'wear': 2.0 is outside [0, 1]" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "out").exists()
