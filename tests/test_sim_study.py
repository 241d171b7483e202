"""Simulated study output: the raw-session files exactly as docs/formats.md and a real rig write them."""

from __future__ import annotations

import csv
import hashlib
import json

import av
import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from tipsense.errors import OutputExistsError, TipsenseError
from tipsense.sim.study import simulate_study

SESSIONS = ("s000", "s001", "s002")


def _motive_rows(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))


def test_study_has_one_raw_session_per_trajectory(tiny_study):
    study = json.loads((tiny_study / "study.json").read_text())
    assert [s["name"] for s in study["sessions"]] == list(SESSIONS)
    assert len({s["build"] for s in study["sessions"]}) == 3
    for name in SESSIONS:
        folder = tiny_study / name
        names = sorted(p.name for p in folder.iterdir())
        assert names == ["cam0.mp4", "cam1.mp4", "mocap.csv", "servo.csv", "session.json", "truth"]
        assert sorted(p.name for p in (folder / "truth").iterdir()) == ["frames.csv", "mocap.csv", "truth.json"]
        session = json.loads((folder / "session.json").read_text())
        assert session["schema"] == "tipsense.session/1"
        assert session["mocap"] == {"file": "mocap.csv", "tip": "tip", "base": "base"}
        assert 0 < session["cameras"]["cam0"]["exposure_s"] < 1 / 30
        assert session["notes"] == ""
        assert set(session) == {"schema", "cameras", "mocap", "servo", "finger", "condition", "notes"}
        assert session["condition"] == study["sessions"][SESSIONS.index(name)]["condition"]
        servo = pd.read_csv(folder / "servo.csv")
        assert list(servo.columns) == ["t", "goal_deg", "present_deg"]
        assert 45 < 1 / np.median(np.diff(servo.t)) < 55 and servo.present_deg.max() > 20


def test_motive_csv_parses_with_plain_csv_reader_into_columns_and_units(tiny_study):
    for name in SESSIONS:
        path = tiny_study / name / "mocap.csv"
        assert b"\r\n" in path.read_bytes()[:400]  # Motive writes CRLF
        rows = _motive_rows(path)
        meta = dict(zip(rows[0][::2], rows[0][1::2]))
        assert meta["Format Version"] == "1.23" and meta["Rotation Type"] == "Quaternion"
        assert meta["Export Frame Rate"] == "60.000000"
        assert rows[1] == []
        assert rows[2][:3] == ["", "Type", "Rigid Body"] and rows[3][:2] == ["", "Name"]
        assert rows[3][2:] == ["tip"] * 8 + ["base"] * 8 and rows[4][1] == "ID"
        assert rows[5][2:10] == ["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"]
        assert rows[6] == ["Frame", "Time (Seconds)"] + ["X", "Y", "Z", "W", "X", "Y", "Z", ""] * 2
        data = rows[7:]
        assert len(data) == int(meta["Total Exported Frames"]) and all(len(r) == 18 for r in data)
        scale = {"Millimeters": 1.0, "Meters": 1000.0}[meta["Length Units"]]
        num = np.array([[float(c) if c else np.nan for c in r] for r in data])
        np.testing.assert_allclose(num[:, 1], np.arange(len(data)) / 60, atol=1e-6)
        truth = pd.read_csv(tiny_study / name / "truth" / "mocap.csv")
        t = json.loads((tiny_study / name / "truth" / "truth.json").read_text())
        rb = Rotation.from_quat(t["base_pose"]["q"])
        ok = ~np.isnan(num[:, 6])
        tip_booth = num[ok, 6:9] * scale
        tip_b = rb.inv().apply(tip_booth - np.array(t["base_pose"]["p"]))
        err = np.linalg.norm(tip_b - truth.loc[ok, ["x", "y", "z"]].to_numpy(), axis=1)
        assert np.median(err) < 0.5 and err.max() < 2.0  # submillimetre noise, right units
        assert np.all(np.isnan(num[~ok, 2:10]))  # untracked: the whole body empty


def _frame_means(path):
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return [(float(f.pts * f.time_base), f.to_ndarray(format="gray").mean()) for f in c.decode(s)]


def test_flash_is_in_both_streams_at_the_right_times(tiny_study):
    for name in SESSIONS:
        folder = tiny_study / name
        truth = json.loads((folder / "truth" / "truth.json").read_text())
        on, off = truth["flash"]["on_host_s"], truth["flash"]["off_host_s"]
        offset = truth["mocap_to_host_s"]
        cam0 = json.loads((folder / "session.json").read_text())["cameras"]["cam0"]
        # a rolling shutter: the last row starts its exposure readout_s after the frame's timestamp
        exposure, readout = cam0["exposure_s"], cam0["readout_s"]
        frames = _frame_means(folder / "cam0.mp4")
        t = np.array([f[0] for f in frames])
        m = np.array([f[1] for f in frames])
        inside = (t >= on) & (t + readout + exposure <= off)
        after = t > off + 0.1
        assert inside.sum() >= 20 and m[inside].min() > 200 and m[inside].min() > m[after].max() + 60
        drop = int(np.argmax(-np.diff(m)))  # the largest drop is at the off edge
        assert t[drop] < off <= t[drop + 1] + readout + exposure
        edge = (t < off) & (t + exposure > off)
        for k in np.flatnonzero(edge):  # partly bright in proportion to the overlap
            frac = (off - t[k]) / exposure
            if 0.2 < frac < 0.8:
                assert m[after].max() < m[k] < m[inside].min()
        rows = _motive_rows(folder / "mocap.csv")[7:]
        host = np.array([float(r[1]) for r in rows]) + offset
        tracked = np.array([r[2] != "" for r in rows])
        assert host[0] < on and host[-1] > off
        assert not tracked[(host >= on) & (host <= off)].any()
        assert tracked[(host > off + 0.05) & (host < off + 0.5)].mean() > 0.7
        assert tracked[(host < on - 0.02)].mean() > 0.7 if (host < on - 0.02).any() else True


def test_video_pts_are_host_clock_exposure_starts(tiny_study):
    frames = pd.read_csv(tiny_study / "s000" / "truth" / "frames.csv")
    for cam in ("cam0", "cam1"):
        t = np.array([f[0] for f in _frame_means(tiny_study / "s000" / f"{cam}.mp4")])
        truth_t = frames[frames.camera == cam].t.to_numpy()
        np.testing.assert_allclose(t, truth_t, atol=1.5 / 90000)
        assert 0.0330 < np.median(np.diff(t)) < 0.0337
    t0 = frames[frames.camera == "cam0"].t.to_numpy()
    t1 = frames[frames.camera == "cam1"].t.to_numpy()
    assert 0.001 < np.median(t1 - t0) < 0.01  # cam1 a few ms after cam0


def _digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kw = dict(trajectories=4, seconds=1.5, size=(64, 48), progress=False,
              conditions=("free", "contact", "payload", "push"))  # one take per condition
    a, b, c = (tmp_path / n for n in "abc")
    simulate_study(a, seed=7, **kw)
    simulate_study(b, seed=7, workers=2, **kw)  # takes recorded in two processes: the same bytes
    simulate_study(c, seed=8, **kw)
    da = _digest(a)
    assert da == _digest(b) and len(da) == 1 + 4 * 8
    dc = _digest(c)
    assert da["s000/cam0.mp4"] != dc["s000/cam0.mp4"] and da["s000/mocap.csv"] != dc["s000/mocap.csv"]
    assert b"creation_time" not in (a / "s000" / "cam0.mp4").read_bytes()


def test_bad_requests_fail_cleanly_without_output(tmp_path):
    with pytest.raises(TipsenseError, match="even"):
        simulate_study(tmp_path / "odd", trajectories=1, seconds=1.0, size=(65, 48), progress=False)
    assert not (tmp_path / "odd").exists()
    (tmp_path / "there").mkdir()
    with pytest.raises(OutputExistsError):
        simulate_study(tmp_path / "there", trajectories=1, seconds=1.0, size=(64, 48), progress=False)
    assert list(tmp_path.iterdir()) == [tmp_path / "there"] or sorted(p.name for p in tmp_path.iterdir()) == ["there"]
