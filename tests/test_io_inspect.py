"""`tipsense inspect`: the DESIGN.md JSON object for Motive CSVs, videos and session folders."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from typer.testing import CliRunner

from tipsense.cli import app

sys.path.insert(0, str(Path(__file__).parent))
from test_io_video import encode, write_pts  # noqa: E402

TD = "timeanddoctor__parse_optitrack_csv__test.csv"
HA = "ha5dzs__optitrack-motive-file-converter__test_markers_enabled.csv"


def run(*args):
    return CliRunner().invoke(app, ["inspect", *map(str, args)])


def last_json(result):
    assert result.exit_code == 0, result.output
    return json.loads(result.output.strip().splitlines()[-1])


def test_motive_json(motive_samples):
    j = last_json(run(motive_samples / TD, "--json"))
    assert {k: j[k] for k in ("format_version", "export_rate_hz", "length_units", "rotation_type", "frames")} == {
        "format_version": "1.23", "export_rate_hz": 120.0, "length_units": "Meters", "rotation_type": "Quaternion", "frames": 300}
    assert list(j["rigid_bodies"]) == ["ernesto_body"] and j["rigid_bodies"]["ernesto_body"]["untracked"] == 1
    assert j["rigid_body_markers"]["ernesto_body:Marker3"]["untracked"] == 1
    assert j["markers"]["ernesto_body:Marker3"]["untracked"] == 0
    # The file says Meters: ranges are in mm (first row x = 3.717927 m).
    assert j["position_units"] == "mm" and 3700 < j["rigid_bodies"]["ernesto_body"]["position_range"]["x"][0] < 3720
    assert j["capture_rate_hz"] == 120.0 and abs(j["duration_s"] - 299 / 120) < 1e-9


def test_motive_markers_gaps_and_table(motive_samples):
    j = last_json(run(motive_samples / HA, "--json"))
    assert j["rigid_bodies"] == {} and len(j["markers"]) == 18
    assert [n for n, v in j["markers"].items() if v["untracked"] == 300] == ["Unlabeled 1051", "Unlabeled 1052", "Unlabeled 1053"]
    r = run(motive_samples / HA)
    assert r.exit_code == 0 and "Unlabeled 1053" in r.output and "Millimeters" in r.output


def test_video_json(tmp_path):
    j = last_json(run(encode(tmp_path / "cam0.mp4", 9), "--json"))
    assert (j["codec"], j["width"], j["height"], j["frame_count"], j["fps"]) == ("h264", 64, 48, 9, 30.0)
    assert abs(j["duration_s"] - 9 / 30) < 1e-6


def test_session_folder(tmp_path, motive_samples):
    d = tmp_path / "s0"
    d.mkdir()
    encode(d / "cam0.mp4", 6)
    encode(d / "cam1.h264", 6, fmt="h264")
    write_pts(d / "cam1.pts", [0, 33, 66, 100, 133, 166])
    shutil.copy(motive_samples / TD, d / "mocap.csv")
    (d / "session.json").write_text('{"mocap": {"tip": "ernesto_body", "base_pose": {"p": [0,0,0], "q": [0,0,0,1]}}}')
    j = last_json(run(d, "--json"))
    assert j["kind"] == "session" and set(j["cameras"]) == {"cam0", "cam1"}
    assert j["cameras"]["cam1"]["frame_count"] == 6 and j["mocap"]["frames"] == 300
    assert j["problems"] == []


def test_bad_input_exit_code(tmp_path):
    f = tmp_path / "x.csv"
    f.write_text("a,b\n1,2\n")
    r = run(f, "--json")
    assert r.exit_code == 2 and "x.csv:1: not a Motive CSV export" in r.output
