"""`tipsense run` for TipNet: one --source per camera, frames paired by time (nearest within half a
frame, as training pairs them), the servo angle from a log or from UDP datagrams, poses with
quaternions, and a trained model tracking an unseen simulated take through the real CLI."""

from __future__ import annotations

import json
import socket
import time

import av
import numpy as np
import pandas as pd
import pytest
from deploy_helpers import FPS, encode_clip, luma_clip, make_tipnet_folder, moving_frames
from typer.testing import CliRunner

from tipsense.cli import app
from tipsense.data.sequences import _pair
from tipsense.deploy.estimator import TipEstimator
from tipsense.deploy.live.loop import run_live
from tipsense.deploy.live.servo_inputs import UdpServo, parse_servo_udp
from tipsense.errors import InputError, TipsenseError

N = 24
CAM1_LOST = (10, 11)  # cam1 dropped these two frames: cam0's frames 10 and 11 have no partner in time


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Two cameras of one rig (cam1 exposes 11 ms after cam0 and lost two frames) and a servo log."""
    d = tmp_path_factory.mktemp("rig")
    cam0 = encode_clip(d / "cam0.mp4", moving_frames(N, seed=0))
    keep = np.setdiff1d(np.arange(N), CAM1_LOST)
    cam1 = encode_clip(d / "cam1.mp4", moving_frames(N, seed=1)[::-1][keep].copy(), times=0.511 + keep / FPS)
    t = np.arange(0.3, 1.6, 0.01)
    servo = d / "servo.csv"
    servo.write_text("t,goal_deg,present_deg\n" + "".join(f"{a:.3f},0,{30 + 25 * np.sin(3 * a):.4f}\n" for a in t))
    run = make_tipnet_folder(d / "run", np.concatenate([luma_clip(cam0), luma_clip(cam1)]))
    return {"cam0": cam0, "cam1": cam1, "servo": servo, "run": run, "dir": d}


def decoded(path):
    with av.open(str(path)) as c:
        frames = list(c.decode(video=0))
    return frames, np.array([f.time for f in frames])


def read_jsonl(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def expected_poses(rig, servo_at):
    """The estimator run by hand: each cam0 frame with cam1's nearest (sequences._pair), the servo
    angle at the frame's time, the state updated only where the pair is within half a frame (an
    unpaired frame gets no cam1 image and reason unpaired)."""
    (f0, t0), (f1, t1) = decoded(rig["cam0"]), decoded(rig["cam1"])
    j, paired = _pair(t0, t1, 0.5 / FPS)
    with TipEstimator.load(rig["run"]) as est:
        poses = [np.r_[e.xyz, e.quat] for e in (est.estimate((f0[k], f1[j[k]] if paired[k] else None), t0[k],
                                                             servo_deg=servo_at(t0[k]), valid=bool(paired[k]),
                                                             reason="unpaired") for k in range(len(f0)))]
    return np.array(poses), paired


def test_two_sources_and_a_servo_log_pair_by_time_like_training(rig, tmp_path):
    log = pd.read_csv(rig["servo"])
    want, paired = expected_poses(rig, lambda t: float(np.interp(t, log["t"], log["present_deg"])))
    assert paired.tolist() == [k not in CAM1_LOST for k in range(N)]
    out = tmp_path / "poses.csv"
    r = CliRunner().invoke(app, ["run", "--model", str(rig["run"]), "--source", str(rig["cam0"]), "--source",
                                 str(rig["cam1"]), "--servo", str(rig["servo"]), "--fast", "--out", "-", "--out", str(out)])
    assert r.exit_code == 0, r.output
    recs = read_jsonl(r.stdout)
    stats = json.loads(r.stderr.strip().splitlines()[-1])["stats"]
    assert stats["frames"] == N and stats["unpaired"] == len(CAM1_LOST) and stats["captured_by_camera"] == [N, N - 2]
    assert [x["frame"] for x in recs] == list(range(N))
    got = np.array([[x[k] for k in ("x", "y", "z", "qx", "qy", "qz", "qw")] for x in recs])
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert [x["valid"] for x in recs] == paired.tolist()
    assert all(x["reason"] == "unpaired" and "cam1 frame" in x["detail"] and "more than half a frame" in x["detail"]
               for x in recs if not x["valid"])
    df = pd.read_csv(out)
    assert list(df.columns) == ["t", "frame", "x", "y", "z", "qx", "qy", "qz", "qw", "valid", "reason",
                                "sigma_x", "sigma_y", "sigma_z", "sigma_deg", "latency_ms"]
    np.testing.assert_allclose(df[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(), got, atol=1e-9)


def test_files_of_two_cameras_play_in_step_on_their_common_clock(rig, capsys):
    """Without --fast each file plays at its own rate from one shared origin, so the second camera's
    frames are there when the first camera's frame of the same moment is estimated."""
    stats = run_live(rig["run"], [str(rig["cam0"]), str(rig["cam1"])], servo=str(rig["servo"]), out="-")
    recs = read_jsonl(capsys.readouterr().out)
    assert stats["captured_by_camera"] == [N, N - 2] and len(recs) == stats["frames"] >= 3
    assert stats["frames"] + stats["dropped"] == N
    assert stats["seconds"] >= (N - 1) / FPS * 0.8  # played at the recording's rate, not as fast as possible
    lost = [x for x in recs if x["frame"] in CAM1_LOST]
    assert all(not x["valid"] for x in lost)
    assert sum(x["valid"] for x in recs) >= len(recs) - len(lost) - 1  # the others found their partner in time


def bound_udp_socket() -> socket.socket:
    """A UDP socket on a port the OS picked and that stays taken: no other process can grab it
    between choosing the port and listening on it."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_a_servo_address_without_host_listens_on_localhost_only():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        # the port is still taken by the probe: binding it again must fail, naming the address
        with pytest.raises(TipsenseError, match=f"--servo udp://:{port}: cannot listen there"):
            UdpServo(f"udp://:{port}")
    assert parse_servo_udp(f"udp://:{port}") == ("127.0.0.1", port)
    assert parse_servo_udp("udp://[::1]:5005") == ("::1", 5005)


def test_servo_angles_over_udp_newest_line_wins_and_junk_is_counted(rig):
    servo = UdpServo("udp://127.0.0.1:0", sock=bound_udp_socket())
    assert servo.address[0] == "127.0.0.1" and servo.address[1] > 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for msg in (b"twelve\n", b"12.5\n", b"0.9 3.0\n1.0 47.25\n"):  # "T ANGLE" lines; the last one counts
            tx.sendto(msg, servo.address)
        # localhost datagrams are not lost; the deadline only bounds a broken receiver
        deadline = time.monotonic() + 60
        while servo.received + servo.bad < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert (servo.received, servo.bad, servo.latest) == (2, 1, 47.25)
    stats = run_live(rig["run"], [str(rig["cam0"]), str(rig["cam1"])], servo=servo, fast=True, out=str(rig["dir"] / "u.jsonl"))
    want, _ = expected_poses(rig, lambda t: 47.25)
    recs = read_jsonl((rig["dir"] / "u.jsonl").read_text())
    np.testing.assert_allclose([[x["x"], x["y"], x["z"]] for x in recs], want[:, :3], atol=1e-5)
    assert stats["servo_received"] == 2 and stats["servo_bad"] == 1 and stats["no_servo"] == 0
    for junk in (b"", b"1 2 3", b"nan", b"\xff\xfe", b"inf\n"):
        assert UdpServo.parse(junk) is None, junk
    assert UdpServo.parse(b" 5 \r\n") == 5.0 and UdpServo.parse(b"1.5 -20") == -20.0


def test_servo_input_errors_and_the_note_for_a_model_without_servo(rig, tmp_path):
    def run(*args):
        return CliRunner().invoke(app, ["run", "--model", str(rig["run"]), "--source", str(rig["cam0"]), *args, "--fast"])

    r = run("--source", str(rig["cam1"]))
    assert r.exit_code == 2 and "trained with the servo angle: give --servo" in r.output
    r = run("--servo", str(rig["servo"]))
    assert r.exit_code == 2 and "reads 2 camera(s) (cam0, cam1): give --source once per camera" in r.output
    r = run("--source", str(rig["cam1"]), "--servo", str(tmp_path / "nope.csv"))
    assert r.exit_code == 2 and "nope.csv" in r.output and "servo log not found" in r.output
    bad = tmp_path / "bad.csv"
    bad.write_text("t,goal_deg,present_deg\n0.1,0,1\n0.2,0,oops\n")
    r = run("--source", str(rig["cam1"]), "--servo", str(bad))
    assert r.exit_code == 2 and "bad.csv:3:3" in r.output
    for wrong in ("udp:/127.0.0.1:9", "tcp://127.0.0.1:9", "udp://127.0.0.1:99999"):
        r = run("--source", str(rig["cam1"]), "--servo", wrong)
        assert r.exit_code == 2 and "--servo" in r.output, wrong
    assert "Traceback" not in r.output

    solo = make_tipnet_folder(tmp_path / "solo", luma_clip(rig["cam0"]), cameras=("cam0",), servo=False)
    # a model without the servo input never opens the servo address: nothing listens on port 9
    r = CliRunner().invoke(app, ["run", "--model", str(solo), "--source", str(rig["cam0"]), "--servo",
                                 "udp://:9", "--fast"])
    assert r.exit_code == 0, r.output
    assert "note: the model does not use the servo angle" in r.stderr
    assert len(read_jsonl(r.stdout)) == N


def test_run_refuses_a_servo_address_it_cannot_listen_on(rig):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        with pytest.raises(TipsenseError, match="cannot listen there"):
            run_live(rig["run"], [str(rig["cam0"]), str(rig["cam1"])], servo=f"udp://127.0.0.1:{busy.getsockname()[1]}")
    with pytest.raises(InputError, match="no such video file"):
        run_live(rig["run"], [str(rig["cam0"]), str(rig["dir"] / "cam9.mp4")], servo=str(rig["servo"]))


@pytest.mark.slow
def test_live_run_with_two_cameras_and_the_servo_log_tracks_the_truth(tmp_path_factory, tiny_study, tmp_path):
    """The real CLI over a take of a simulated study: both cameras, the servo log, the exported graph;
    on the frames whose labels training never saw, the tip follows the simulator's truth far better
    than the training split's mean does."""
    from deploy_helpers import prepared_dataset, trained_tipnet
    from scipy.spatial.transform import Rotation

    from tipsense.deploy.export import export_onnx

    run = trained_tipnet(tmp_path_factory, tiny_study)
    dataset = prepared_dataset(tmp_path_factory, tiny_study)
    take = "s001"
    onnx_file = export_onnx(run, tmp_path / "tipnet.onnx")
    session = tiny_study / take
    out = tmp_path / "poses.jsonl"
    r = CliRunner().invoke(app, ["run", "--model", str(onnx_file), "--source", str(session / "cam0.mp4"), "--source",
                                 str(session / "cam1.mp4"), "--servo", str(session / "servo.csv"), "--fast", "--out", str(out)])
    assert r.exit_code == 0, r.output
    recs = pd.DataFrame(read_jsonl(out.read_text()))
    truth = pd.read_csv(session / "truth" / "frames.csv")
    truth = truth[truth["camera"] == "cam0"].set_index("frame_index")
    assert list(recs["frame"]) == list(truth.index)  # one line per frame, in order
    assert (recs["reason"] != "unpaired").mean() > 0.95  # the two cameras pair within half a frame
    # The sync flash is flagged (the estimator's own checks), and little else is.
    flash = json.loads((session / "truth" / "truth.json").read_text())["flash"]
    in_flash = ((recs["t"] >= flash["on_host_s"]) & (recs["t"] + 0.02 <= flash["off_host_s"])).to_numpy()
    print("flagged:", recs.loc[~recs["valid"], "reason"].value_counts().to_dict(), "of", len(recs), "frames;",
          in_flash.sum(), "in the flash")
    assert (~recs.loc[in_flash, "valid"]).mean() >= 0.95 and (recs.loc[in_flash, "reason"] == "flash").mean() >= 0.9
    assert (~recs.loc[~in_flash, "valid"]).mean() < 0.05
    # Scored on the frames of the split's test part (training never saw their labels), from half a
    # second after the sync flash, the same frames as before the estimator flagged frames.
    table = pd.read_parquet(dataset / "frames.parquet")
    test_rows = table[table["cache_index"].isin(json.loads((run / "split.json").read_text())["test"])]
    test_frames = set(test_rows.loc[(test_rows["trajectory"] == take) & (test_rows["camera"] == "cam0"), "frame_index"])
    keep = ((recs["t"] > flash["off_host_s"] + 0.5) & recs["frame"].isin(test_frames)).to_numpy()
    got = recs.loc[keep, ["x", "y", "z"]].to_numpy()
    want = truth.loc[recs.loc[keep, "frame"], ["x", "y", "z"]].to_numpy()
    assert keep.sum() > 15
    err = np.linalg.norm(got - want, axis=1).mean()
    train_mean = np.array(json.loads((run / "model.json").read_text())["targets"]["mean"])
    err_mean = np.linalg.norm(want - train_mean, axis=1).mean()  # the `mean` baseline
    print(f"live mean error {err:.2f} mm, mean baseline {err_mean:.2f} mm")
    assert err < 0.4 * err_mean, (err, err_mean)
    assert np.corrcoef(got[:, 0], want[:, 0])[0, 1] > 0.9
    # Orientation: a unit quaternion per frame, well closer to the truth than no rotation at all.
    # Half of no rotation's error: three starts of the image path (random, the corpus of 96 takes,
    # that of 192) gave 10.8, 9.7 and 10.6 deg here against no rotation's 26.4, each side of 0.4x.
    q = recs.loc[keep, ["qx", "qy", "qz", "qw"]].to_numpy()
    q_true = truth.loc[recs.loc[keep, "frame"], ["qx", "qy", "qz", "qw"]].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    ang = np.degrees((Rotation.from_quat(q) * Rotation.from_quat(q_true).inv()).magnitude()).mean()
    ang_none = np.degrees(Rotation.from_quat(q_true).magnitude()).mean()
    print(f"orientation error {ang:.2f} deg, no rotation {ang_none:.2f} deg")
    assert ang < 0.5 * ang_none, (ang, ang_none)
