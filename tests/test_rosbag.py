"""rosbag2 takes (sqlite3 and MCAP) read without ROS: cameras, mocap bodies and servo come back as the
structures prepare reads from MP4 + Motive CSV + servo log, on the header stamps; a bag's summary;
clear errors for what is not there; and the motion sync works on a bag take as on files."""

from __future__ import annotations

import av
import numpy as np
import pytest

pytest.importorskip("rosbags")

from bag_writer import write_bag  # noqa: E402
from independent_recorder import record_take  # noqa: E402
from sync_helpers import measure_offset  # noqa: E402
from tipsense.errors import InputError  # noqa: E402
from tipsense.io.motive import read_motive  # noqa: E402
from tipsense.io.rosbag import inspect_bag, read_bag_take  # noqa: E402
from tipsense.io.video import open_video  # noqa: E402

OFFSET = 731.5127


@pytest.fixture(scope="module")
def short_take(tmp_path_factory):
    return record_take(tmp_path_factory.mktemp("bagtake") / "s", seed=21, offset_s=OFFSET, seconds=4.0)


def _servo(take):
    t = take.frame_t[0] + np.arange(0, 4.0, 0.01)
    return t, 20 * np.sin(2 * np.pi * 0.5 * (t - t[0]))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_bag_take_reads_back_as_prepare_holds_a_take(short_take, tmp_path, storage):
    servo_t, servo_deg = _servo(short_take)
    topics = write_bag(tmp_path / "bag", short_take.folder, offset_s=OFFSET, storage=storage, raw_cam1=True,
                       servo=(servo_t, servo_deg))
    bag = read_bag_take(tmp_path / "bag", topics, servo_joint="servo")
    assert bag.storage == storage and sorted(bag.cameras) == ["cam0", "cam1"]

    video = list(open_video(short_take.folder / "cam0.mp4").frames())
    cam0, cam1 = bag.cameras["cam0"], bag.cameras["cam1"]
    assert cam0.frame_count == cam1.frame_count == len(video)
    assert (cam0.width, cam0.height) == (160, 120) and cam0.fps == pytest.approx(30, rel=0.01)
    np.testing.assert_allclose(cam0.timestamps(), [t for _, t, _ in video], atol=2e-6)  # header stamps, host clock
    np.testing.assert_allclose(cam1.timestamps(), [t + 0.002 for _, t, _ in video], atol=2e-6)
    for (i, t, jpeg), (_, _, raw), (_, _, mp4) in zip(cam0.frames(), cam1.frames(), video):
        assert jpeg.shape == mp4.shape == raw.shape
        assert np.abs(jpeg.astype(int) - mp4).mean() < 2.0  # JPEG at quality 95
        np.testing.assert_array_equal(raw, mp4)  # bgr8 with a padded row step, exactly
    first = next(cam0.frames(fmt=None))[2]
    assert isinstance(first, av.VideoFrame)  # what prepare's luma path takes from a decoder

    csv = read_motive(short_take.folder / "mocap.csv")
    assert bag.mocap.meta["export_rate_hz"] == pytest.approx(60.0)
    for role in ("tip", "base"):
        ours, theirs = bag.mocap.body(role), csv.body(role)
        # the mocap's samples where the CSV has them, lost where it lost them, on the mocap's clock
        lost = ~np.isfinite(theirs["x"].to_numpy())
        first_tracked = int(np.flatnonzero(~lost)[0])
        theirs = theirs.iloc[first_tracked:].reset_index(drop=True)
        theirs = theirs.iloc[: len(ours)]
        np.testing.assert_array_equal(np.isfinite(ours["x"].to_numpy()), np.isfinite(theirs["x"].to_numpy()))
        np.testing.assert_allclose(ours["t"], theirs["t_file"], atol=2e-6)
        cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
        np.testing.assert_allclose(ours[cols].to_numpy(), theirs[cols].to_numpy(), atol=1e-9)
    np.testing.assert_allclose(bag.servo["t"], servo_t, atol=2e-6)
    np.testing.assert_allclose(bag.servo["present_deg"], servo_deg, atol=1e-9)
    assert bag.servo["goal_deg"].isna().all()  # a JointState carries no goal

    info = inspect_bag(tmp_path / "bag")
    assert info["storage"] == storage
    assert info["topics"]["/cam0/image_raw/compressed"]["type"] == "sensor_msgs/msg/CompressedImage"
    assert info["topics"]["/cam0/image_raw/compressed"]["count"] == len(video)
    assert info["topics"]["/cam0/image_raw/compressed"]["rate_hz"] == pytest.approx(30, rel=0.02)
    assert info["topics"]["/rigid_bodies/tip/pose"]["type"] == "geometry_msgs/msg/PoseStamped"
    assert info["topics"]["/servo/joint_states"]["count"] == servo_t.size
    assert info["duration_s"] == pytest.approx(info["end_s"] - info["start_s"])


def test_what_is_missing_or_wrong_is_named(short_take, tmp_path):
    topics = write_bag(tmp_path / "bag", short_take.folder, offset_s=OFFSET, storage="mcap")
    with pytest.raises(InputError, match="no topic '/cam9' in the bag"):
        read_bag_take(tmp_path / "bag", {**topics, "cam1": "/cam9"})
    with pytest.raises(InputError, match="holds geometry_msgs/msg/PoseStamped, expected sensor_msgs"):
        read_bag_take(tmp_path / "bag", {**topics, "cam0": topics["tip"]})
    with pytest.raises(InputError, match="unknown role"):
        read_bag_take(tmp_path / "bag", {**topics, "imu": "/imu"})
    with pytest.raises(InputError, match="not a rosbag2 folder"):
        inspect_bag(short_take.folder)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(InputError, match="cannot read the rosbag2"):
        inspect_bag(tmp_path / "broken")


def test_the_motion_sync_finds_the_offset_of_a_bag_take(tmp_path):
    """A 30 s take recorded into an MCAP bag: the same offset as from the files, within 2 ms."""
    take = record_take(tmp_path / "long", seed=2, offset_s=OFFSET, seconds=30.0)
    topics = write_bag(tmp_path / "bag", take.folder, offset_s=OFFSET, storage="mcap")
    bag = read_bag_take(tmp_path / "bag", topics)
    res = measure_offset(bag.cameras["cam0"].frames(), take.exposure_s, bag.mocap)
    assert res.method == "motion", res.reason
    assert abs(res.offset_s - OFFSET) < 0.002


def test_session_json_names_a_bag(tmp_path):
    from tipsense.io.rosbag import rosbag_spec

    (tmp_path / "take_0").mkdir()
    sj = tmp_path / "session.json"
    topics = {"cam0": "/cam0/image_raw/compressed", "tip": "/tip/pose", "servo": "/joint_states"}
    bag, got, joint, exposure, readout = rosbag_spec(sj, {"path": "take_0", "topics": topics, "servo_joint": "servo",
                                                          "exposure_s": 0.01, "readout_s": {"cam0": 0.023}})
    assert bag == tmp_path / "take_0" and got == topics and joint == "servo" and exposure == {"cam0": 0.01}
    assert readout == {"cam0": 0.023}
    for spec, where in ((["take_0"], "key rosbag:"), ({"topics": topics}, "key rosbag.path"),
                        ({"path": "take_0", "topics": {"cam0": "/c"}}, "key rosbag.topics.tip: missing"),
                        ({"path": "take_0", "topics": {**topics, "imu": "/imu"}}, "key rosbag.topics.imu: unknown role"),
                        ({"path": "take_0", "topics": {**topics, "tip": 3}}, "key rosbag.topics.tip: expected a topic"),
                        ({"path": "take_0", "topics": topics, "joint": "x"}, "key rosbag.joint: unknown"),
                        ({"path": "take_0", "topics": topics, "exposure_s": {"cam1": 0.01}}, "key rosbag.exposure_s.cam1: no such camera"),
                        ({"path": "take_0", "topics": topics, "exposure_s": -1}, "key rosbag.exposure_s: expected seconds"),
                        ({"path": "take_0", "topics": topics, "readout_s": {"cam0": -0.02}},
                         "key rosbag.readout_s.cam0: expected a number of seconds, 0 or more"),
                        ({"path": "elsewhere", "topics": topics}, "rosbag folder not found")):
        with pytest.raises(InputError, match=where):
            rosbag_spec(sj, spec)
