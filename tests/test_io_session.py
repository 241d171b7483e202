"""Session folder resolution: defaults, session.json, and the errors a user can act on."""

from __future__ import annotations

import json
import shutil

import pytest

from tipsense.errors import InputError
from tipsense.io.session import load_session

NS = "neuma-script__pool-experiment__optitrack.csv"


@pytest.fixture
def folder(tmp_path, motive_samples):
    d = tmp_path / "s000"
    d.mkdir()
    (d / "cam0.mp4").write_bytes(b"\0")  # resolution only looks at names, never decodes
    shutil.copy(motive_samples / NS, d / "mocap.csv")
    return d


def test_defaults(folder):
    (folder / "cam1.h264").write_bytes(b"\0")
    (folder / "cam1.pts").write_text("# timecode format v2\n0\n")
    (folder / "cam10.mkv").write_bytes(b"\0")
    s = load_session(folder)
    assert s.name == "s000" and s.path == folder
    assert list(s.cameras) == ["cam0", "cam1", "cam10"]
    assert s.cameras["cam0"].video == folder / "cam0.mp4" and s.cameras["cam0"].pts is None
    assert s.cameras["cam1"].pts == folder / "cam1.pts"
    assert s.mocap_file == folder / "mocap.csv"
    assert (s.tip, s.base, s.base_pose, s.servo_file, s.finger, s.notes) == ("tip", "base", None, None, {}, "")


def test_servo_found_when_present(folder):
    (folder / "servo.csv").write_text("t,goal_deg,present_deg\n")
    assert load_session(folder).servo_file == folder / "servo.csv"


def test_session_json(folder):
    (folder / "left.h264").write_bytes(b"\0")
    (folder / "left.txt").write_text("# timecode format v2\n0\n")
    shutil.move(folder / "mocap.csv", folder / "take.csv")
    cfg = {
        "schema": "tipsense.session/1",
        "cameras": {"cam0": "cam0.mp4", "cam1": {"video": "left.h264", "pts": "left.txt", "exposure_s": 0.02,
                                                           "readout_s": 0.023}},
        "mocap": {"file": "take.csv", "tip": "Cue Stick", "base_pose": {"p": [0, 0, 0], "q": [0, 0, 0, 1]}},
        "finger": {"build": "A", "marker": False},
        "notes": "hello",
    }
    (folder / "session.json").write_text(json.dumps(cfg))
    s = load_session(folder)
    assert s.cameras["cam1"].pts == folder / "left.txt" and s.cameras["cam1"].exposure_s == 0.02
    assert s.cameras["cam1"].readout_s == 0.023 and s.cameras["cam0"].readout_s == 0.0  # absent: all rows at once
    assert s.mocap_file == folder / "take.csv" and s.tip == "Cue Stick" and s.base == "base"
    assert s.base_pose == {"p": [0, 0, 0], "q": [0, 0, 0, 1]}
    assert s.finger == {"build": "A", "marker": False} and s.notes == "hello"


def test_folder_missing(tmp_path):
    with pytest.raises(InputError, match="session folder not found"):
        load_session(tmp_path / "nope")


def test_no_camera(folder):
    (folder / "cam0.mp4").unlink()
    with pytest.raises(InputError, match="no camera video"):
        load_session(folder)


def test_no_mocap(folder):
    (folder / "mocap.csv").unlink()
    with pytest.raises(InputError, match=r"mocap\.csv: mocap file not found"):
        load_session(folder)


def test_json_error_has_line_and_column(folder):
    (folder / "session.json").write_text('{\n  "schema": "tipsense.session/1",\n  "notes": oops\n}\n')
    with pytest.raises(InputError, match=r"session\.json:3:12: not valid JSON"):
        load_session(folder)


def test_unknown_schema(folder):
    (folder / "session.json").write_text('{"schema": "tipsense.session/9"}')
    with pytest.raises(InputError, match="unknown schema 'tipsense.session/9'"):
        load_session(folder)


def test_named_video_missing(folder):
    (folder / "session.json").write_text('{"cameras": {"cam0": "cam0.mp4", "cam1": "cam1.mp4"}}')
    with pytest.raises(InputError, match=r"cam1\.mp4: camera cam1: video file not found"):
        load_session(folder)


@pytest.mark.parametrize("pose", [
    '{"p": [0, 0]}',  # too short
    '{"p": ["a", 0, 0], "q": [0, 0, 0, 1]}',  # not a number
    '{"p": [0, 0, 0], "q": [0, 0, 0, 0]}',  # no rotation
])
def test_bad_base_pose(folder, pose):
    (folder / "session.json").write_text('{"mocap": {"base_pose": %s}}' % pose)
    with pytest.raises(InputError, match="base_pose must be"):
        load_session(folder)


def test_units_condition_recorded(folder):
    (folder / "session.json").write_text(json.dumps(
        {"mocap": {"units": "cm"}, "condition": "payload", "recorded": "2026-03-01T14:05:00"}))
    s = load_session(folder)
    assert (s.mocap_units, s.condition, s.recorded) == ("cm", "payload", "2026-03-01T14:05:00")


def test_units_condition_recorded_absent(folder):
    s = load_session(folder)
    assert (s.mocap_units, s.condition, s.recorded) == (None, None, None)


@pytest.mark.parametrize("cfg, message", [
    ({"finger": "A"}, 'key finger: expected an object, got "A"'),
    ({"mocap": {"file": 5}}, "key mocap.file: expected a non-empty string, got 5"),
    ({"mocap": 3}, "key mocap: expected an object"),
    ({"mocap": {"units": "inch"}}, 'key mocap.units: expected one of "mm", "m", "cm", got "inch"'),
    ({"mocap": {"tip": ["tip"]}}, "key mocap.tip: expected a non-empty string"),
    ({"cameras": []}, "key cameras: expected a non-empty object"),
    ({"cameras": {"cam0": 7}}, "key cameras.cam0: expected a file name"),
    ({"cameras": {"cam0": {"pts": "a.pts"}}}, 'key cameras.cam0: expected "video"'),
    ({"cameras": {"cam0": {"video": "cam0.mp4", "exposure_s": -1}}},
     "key cameras.cam0.exposure_s: expected a positive number of seconds, got -1"),
    ({"cameras": {"cam0": {"video": "cam0.mp4", "exposure_s": True}}}, "key cameras.cam0.exposure_s"),
    ({"cameras": {"cam0": {"video": "cam0.mp4", "readout_s": -0.01}}},
     "key cameras.cam0.readout_s: expected a number of seconds, 0 or more, got -0.01"),
    ({"servo": 1}, "key servo: expected a file name or null, got 1"),
    ({"notes": None}, "key notes: expected a string, got null"),
    ({"condition": ""}, 'key condition: expected a non-empty string, got ""'),
    ({"recorded": "yesterday"}, 'key recorded: expected an ISO 8601 time'),
    ({"finger": {"marker": "yes"}}, 'key finger.marker: expected true or false, got "yes"'),
    ({"schema": 1}, "key schema: expected a string, got 1"),
])
def test_wrong_type_names_file_and_key(folder, cfg, message):
    (folder / "session.json").write_text(json.dumps(cfg))
    with pytest.raises(InputError) as e:
        load_session(folder)
    assert str(e.value).startswith(f"{folder / 'session.json'}: ")
    assert message in str(e.value)


def test_unknown_keys_warn_and_are_ignored(folder, capsys):
    (folder / "session.json").write_text(json.dumps(
        {"mocpa": {}, "mocap": {"fiel": "x.csv"}, "finger": {"colour": "black"}}))
    s = load_session(folder)
    err = capsys.readouterr().err
    assert "warning:" in err and "unknown key mocpa" in err and "unknown key mocap.fiel" in err
    assert "colour" not in err  # finger is the lab's own description
    assert s.mocap_file == folder / "mocap.csv" and s.finger == {"colour": "black"}
