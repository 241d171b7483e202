"""`tipsense prepare` on a take recorded as a rosbag2 (sqlite3 and MCAP): the twin's frames of both
cameras and its Motive export written into a bag on their header stamps (camera: host clock, mocap:
its own clock, a clock offset apart), named by session.json's rosbag block. The labels come within
0.4 mm RMS of the twin's truth and the offset within 2 ms, as for the files themselves."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

pytest.importorskip("rosbags")

from bag_writer import write_bag  # noqa: E402
from tipsense.commands import app  # noqa: E402


def _bag_session(tmp_path, take, storage: str):
    folder = tmp_path / f"{take.name}_{storage}"
    folder.mkdir()
    truth = json.loads((take / "truth" / "truth.json").read_text())
    topics = write_bag(folder / "take_0", take, offset_s=truth["mocap_to_host_s"], storage=storage, cameras=("cam0", "cam1"))
    rig = json.loads((take / "session.json").read_text())
    session = {"schema": "tipsense.session/1", "condition": rig.get("condition", "free"),
               "rosbag": {"path": "take_0", "topics": topics,
                          "exposure_s": {c: v["exposure_s"] for c, v in rig["cameras"].items()},
                          "readout_s": {c: v["readout_s"] for c, v in rig["cameras"].items()}}}
    (folder / "session.json").write_text(json.dumps(session))
    shutil.copytree(take / "truth", folder / "truth")  # the sync never reads it; the report compares with it
    return folder, truth["mocap_to_host_s"]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_prepare_on_a_bag_take_matches_the_truth(tiny_study, tmp_path, storage):
    # s002: the take whose files (MP4 + Motive CSV) prepare within 2 ms at this tiny size; the
    # others sit near 2 ms from their files too (benchmarks/sync_accuracy.py on the tiny study)
    take = tiny_study / "s002"
    session, offset = _bag_session(tmp_path, take, storage)
    out = tmp_path / "ds"
    res = CliRunner().invoke(app, ["prepare", str(session), "--out", str(out), "--size", "32x32", "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    (s,) = summary["sessions"].values()
    assert abs(s["truth_error_ms"]) < 2.0, s
    info = json.loads((out / "meta" / "info.json").read_text())
    (sync,) = [v["sync"] for v in info["sessions"].values()]
    assert sync["offset_bounds_s"][0] <= sync["mocap_to_host_s"] <= sync["offset_bounds_s"][1]
    frames = pd.read_parquet(out / "frames.parquet")
    assert sorted(frames["camera"].unique()) == ["cam0", "cam1"]
    truth = pd.read_csv(take / "truth" / "frames.csv")
    valid = frames[frames["valid"]]
    both = valid.merge(truth, on=["camera", "frame_index"], suffixes=("", "_true"))
    assert len(both) == len(valid) > 0.5 * len(frames)  # the rest: the flash and before the mocap starts
    # the header stamps (host clock), written from the MP4's pts: within one 90 kHz tick of the truth
    np.testing.assert_allclose(both["t"], both["t_true"], atol=1.2e-5)
    d = both[["x", "y", "z"]].to_numpy() - both[["x_true", "y_true", "z_true"]].to_numpy()
    assert np.sqrt(np.mean(np.sum(d**2, axis=1))) < 0.4
    for cam in ("cam0", "cam1"):  # the seed's per-trajectory video, encoded from the bag's images
        assert (out / "trajectories" / session.name / f"{cam}.mp4").stat().st_size > 0


def test_a_bag_session_with_a_video_beside_it_is_refused(tiny_study, tmp_path):
    session, _ = _bag_session(tmp_path, tiny_study / "s001", "mcap")
    cfg = json.loads((session / "session.json").read_text())
    cfg["cameras"] = {"cam0": "cam0.mp4"}
    (session / "session.json").write_text(json.dumps(cfg))
    res = CliRunner().invoke(app, ["prepare", str(session), "--out", str(tmp_path / "ds"), "--no-progress"])
    assert res.exit_code == 2 and "session.json: key cameras: a session with a rosbag takes its cameras" in res.output
    assert not (tmp_path / "ds").exists()


def test_inspect_lists_a_bags_topics_and_a_bag_sessions_roles(tiny_study, tmp_path):
    session, _ = _bag_session(tmp_path, tiny_study / "s001", "sqlite3")
    res = CliRunner().invoke(app, ["inspect", str(session / "take_0"), "--json"])
    assert res.exit_code == 0, res.output
    bag = json.loads(res.output.strip().splitlines()[-1])
    assert bag["kind"] == "rosbag" and bag["storage"] == "sqlite3"
    cam0 = bag["topics"]["/cam0/image_raw/compressed"]
    assert cam0["type"] == "sensor_msgs/msg/CompressedImage" and cam0["rate_hz"] == pytest.approx(30, rel=0.05)
    assert bag["topics"]["/rigid_bodies/tip/pose"]["type"] == "geometry_msgs/msg/PoseStamped"
    human = CliRunner().invoke(app, ["inspect", str(session / "take_0")], env={"COLUMNS": "200"})  # no wrapping
    assert human.exit_code == 0 and "/cam1/image_raw/compressed" in human.output and "sqlite3" in human.output
    cfg = json.loads((session / "session.json").read_text())
    cfg["rosbag"]["topics"]["base"] = "/nobody/pose"
    (session / "session.json").write_text(json.dumps(cfg))
    res = CliRunner().invoke(app, ["inspect", str(session), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["rosbag"]["storage"] == "sqlite3"
    assert summary["problems"] == ["take_0: no topic '/nobody/pose' for base (has: /cam0/image_raw/compressed, "
                                   "/cam1/image_raw/compressed, /rigid_bodies/base/pose, /rigid_bodies/tip/pose)"]
