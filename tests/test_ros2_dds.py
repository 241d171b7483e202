"""ROS 2 without a ROS install: tipsense's estimates reach a DDS subscriber in another process
(loopback only) as PoseWithCovarianceStamped + DiagnosticStatus under ROS 2's names, and JointState
messages from another process become servo angles. Plus the wire format against rosbags' ROS 2 CDR."""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from tipsense.errors import TipsenseError  # noqa: E402
from tipsense.io import ros2  # noqa: E402
from tipsense.io import ros2_msgs as msgs  # noqa: E402

PEER = Path(__file__).with_name("dds_peer.py")
# Cyclone DDS on the loopback interface only: no multicast, unicast discovery of 127.0.0.1's ports.
LOOPBACK = ("<CycloneDDS><Domain Id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
            "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
            "<MaxAutoParticipantIndex>30</MaxAutoParticipantIndex><Peers><Peer Address='127.0.0.1'/></Peers>"
            "</Discovery></Domain></CycloneDDS>")


@pytest.fixture
def loopback_domain(monkeypatch):
    """A domain of its own (ROS_DOMAIN_ID) on the loopback interface, for this process and its peers."""
    monkeypatch.setenv("CYCLONEDDS_URI", LOOPBACK)
    domain = random.randint(1, 200)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    return domain


def _start_peer(*args) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, str(PEER), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    return p


ESTIMATES = [
    {"frame": 0, "t": 1766570000.123456, "x": 12.345678, "y": -3.25, "z": 101.5, "qx": 0.0, "qy": 0.1305262,
     "qz": 0.0, "qw": 0.9914449, "sigma_mm": [0.8, 1.2, 2.5], "sigma_deg": 1.5, "valid": True, "reason": ""},
    {"frame": 1, "t": 1766570000.156789, "x": 12.9, "y": -3.0, "z": 101.1, "qx": 0.0, "qy": 0.13,
     "qz": 0.0, "qw": 0.9915136, "sigma_mm": [0.9, 1.1, 2.4], "sigma_deg": 1.4, "valid": False, "reason": "flash"},
    {"frame": 2, "t": 1766570000.190122, "x": 13.2, "y": -2.75, "z": 100.9, "qx": 0.0, "qy": 0.129,
     "qz": 0.0, "qw": 0.9916446, "sigma_mm": [5.0, 6.0, 7.0], "sigma_deg": 9.0, "valid": False, "reason": "out_of_range"},
    {"frame": 3, "t": 1766570000.223455, "x": 13.4, "y": -2.5, "z": 100.8, "valid": True},  # no orientation, no sigma
]


def test_estimates_reach_a_dds_subscriber_with_ros2_names(loopback_domain):
    peer = _start_peer("subscribe", "/finger/tip", str(len(ESTIMATES)), "40")
    try:
        assert peer.stdout.readline().strip() == "ready"
        pub = ros2.Ros2Publisher("/finger/tip", backend="dds")
        try:
            assert pub.wait_for_subscribers(1, timeout_s=30), "the subscriber was never discovered"
            for rec in ESTIMATES:
                pub.publish(rec)
            out, err = peer.communicate(timeout=60)
        finally:
            pub.close()
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.communicate()
    seen = json.loads(out.strip().splitlines()[-1])
    assert len(seen["poses"]) == len(ESTIMATES) and len(seen["status"]) == len(ESTIMATES), err
    for rec, pose, st in zip(ESTIMATES, seen["poses"], seen["status"]):
        assert pose["frame_id"] == "finger_base"
        assert pose["sec"] + pose["nanosec"] * 1e-9 == pytest.approx(rec["t"], abs=1e-6)
        np.testing.assert_allclose(pose["position"], [rec["x"] / 1000, rec["y"] / 1000, rec["z"] / 1000], atol=1e-6)
        cov = np.array(pose["covariance"]).reshape(6, 6)
        assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0  # independent axes: a diagonal matrix
        if "sigma_mm" in rec:
            np.testing.assert_allclose(np.diag(cov)[:3], (np.array(rec["sigma_mm"]) / 1000) ** 2, rtol=1e-12)
            np.testing.assert_allclose(np.diag(cov)[3:], math.radians(rec["sigma_deg"]) ** 2, rtol=1e-12)
            np.testing.assert_allclose(pose["orientation"], [rec["qx"], rec["qy"], rec["qz"], rec["qw"]])
        else:
            assert pose["orientation"] == [0.0, 0.0, 0.0, 1.0]
            np.testing.assert_allclose(np.diag(cov), ros2.UNKNOWN_VARIANCE)
        assert st["name"] == "/finger/tip"
        assert st["level"] == (msgs.OK if rec["valid"] else msgs.WARN)
        assert st["message"] == (rec.get("reason") or "ok")
        assert st["values"]["frame"] == str(rec["frame"])


def test_joint_states_from_another_process_become_servo_angles(loopback_domain):
    servo = ros2.Ros2ServoInput("/servo/joint_states", joint="servo", backend="dds")
    peer = _start_peer("publish-joints", "/servo/joint_states", "30")
    t0 = 1766570100.0
    lines = [{"t": t0 + 0.01 * k, "name": ["wrist", "servo"], "position": [0.3, math.radians(2.0 * k)]} for k in range(20)]
    for k in (5, 12, 19):  # no such joint: ignored, counted
        lines.insert(k, {"t": t0 + 0.01 * k + 0.0055, "name": ["wrist"], "position": [0.3]})
    try:
        out, err = peer.communicate("".join(json.dumps(x) + "\n" for x in lines), timeout=60)
        assert json.loads(out.strip().splitlines()[-1])["matched"] >= 1, err
        # the peer has sent everything: wait for the last samples, until all are in or none came for 1 s
        # (a best-effort sample that was dropped never comes)
        deadline, seen, quiet_from = time.monotonic() + 10, -1, time.monotonic()
        while servo.received + servo.bad < len(lines) and time.monotonic() < deadline:
            if servo.received + servo.bad != seen:
                seen, quiet_from = servo.received + servo.bad, time.monotonic()
            elif time.monotonic() - quiet_from > 1.0:
                break
            time.sleep(0.05)
        t, deg = servo.samples()
        # The reader is best effort, as ROS 2's sensor readers are (a best-effort publisher matches no
        # reliable reader), so a loaded machine may drop a sample; every one that arrives is exact.
        assert servo.received >= 17 and servo.bad >= 1, (servo.received, servo.bad)
        assert "no joint 'servo'" in servo.problem
        k = np.rint((t - t0) / 0.01).astype(int)
        np.testing.assert_allclose(t, t0 + 0.01 * k, atol=1e-6)
        np.testing.assert_allclose(deg, 2.0 * k, atol=1e-9)
        assert k.min() <= 1 and k.max() == 19  # samples on both sides of the interpolation below
        assert servo.at(t0 + 0.015) == pytest.approx(3.0, abs=1e-4)  # between two samples (epoch-time float64)
        assert servo.at(t0 + 5.0) == pytest.approx(38.0)  # after the last: the newest
    finally:
        servo.close()
        if peer.poll() is None:
            peer.kill()
            peer.communicate()


def test_our_messages_are_ros2_cdr_byte_for_byte():
    """What a ROS 2 node decodes: the same bytes rosbags' ROS 2 serializer writes for these messages."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    rec = ESTIMATES[1]
    pose = ros2.pose_with_covariance(rec)
    sec, ns = ros2.stamp(rec["t"])
    ours = msgs.PoseWithCovarianceStamped(
        header=msgs.Header(stamp=msgs.Time(sec=sec, nanosec=ns), frame_id="finger_base"),
        pose=msgs.PoseWithCovariance(pose=msgs.Pose(msgs.Point(*pose["position"]), msgs.Quaternion(*pose["orientation"])),
                                     covariance=pose["covariance"]))
    theirs = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), frame_id="finger_base"),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*pose["position"]),
                                             orientation=T["geometry_msgs/msg/Quaternion"](*pose["orientation"])),
            covariance=np.array(pose["covariance"])))
    assert ours.serialize() == bytes(store.serialize_cdr(theirs, "geometry_msgs/msg/PoseWithCovarianceStamped"))
    level, message, values = ros2.status_of(rec)
    ours = msgs.DiagnosticStatus(level=level, name="/finger/tip", message=message, values=[msgs.KeyValue(k, v) for k, v in values])
    theirs = T["diagnostic_msgs/msg/DiagnosticStatus"](level=level, name="/finger/tip", message=message, hardware_id="",
                                                      values=[T["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in values])
    assert ours.serialize() == bytes(store.serialize_cdr(theirs, "diagnostic_msgs/msg/DiagnosticStatus"))
    js = msgs.JointState(header=msgs.Header(stamp=msgs.Time(sec=3, nanosec=4)), name=["servo"], position=[0.25], velocity=[], effort=[])
    theirs = T["sensor_msgs/msg/JointState"](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=4), frame_id=""),
                                             name=["servo"], position=np.array([0.25]), velocity=np.array([]), effort=np.array([]))
    assert js.serialize() == bytes(store.serialize_cdr(theirs, "sensor_msgs/msg/JointState"))
    # the type names ROS 2's rmw gives these messages on the wire
    assert msgs.PoseWithCovarianceStamped.__idl_typename__ == "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
    assert msgs.JointState.__idl_typename__ == "sensor_msgs::msg::dds_::JointState_"


def test_names_stamps_and_domain_are_checked():
    assert ros2.dds_topic("finger/tip") == "rt/finger/tip"
    assert ros2.dds_topic("/finger/tip") == "rt/finger/tip"
    for bad in ("", "/finger tip", "/9lives", "//x", "rt:/x"):
        with pytest.raises(TipsenseError, match="not a ROS 2 topic name"):
            ros2.ros_topic(bad)
    assert ros2.stamp(12.9999999999) == (13, 0)
    sec, ns = ros2.stamp(1766570000.123456)
    assert sec == 1766570000 and abs(ns - 123456000) < 300  # float64 holds epoch seconds to ~240 ns
    assert ros2.domain_id({}) == 0 and ros2.domain_id({"ROS_DOMAIN_ID": " 42 "}) == 42
    for bad in ("-1", "233", "one"):
        with pytest.raises(TipsenseError, match="ROS_DOMAIN_ID"):
            ros2.domain_id({"ROS_DOMAIN_ID": bad})
    assert ros2.servo_topic("ros2:/servo/joint_states") == "/servo/joint_states"
    with pytest.raises(TipsenseError, match="ros2:TOPIC"):
        ros2.servo_topic("udp://:9000")
