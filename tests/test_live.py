"""Live pose stream: one JSON record per frame, CSV and UDP outputs, latest-frame-wins dropping with
a really slow estimator, corrupt frames skipped, Ctrl-C exits 0, and clear errors for bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from deploy_helpers import FPS, decode_clip, encode_clip, make_model_folder, moving_frames
from typer.testing import CliRunner

from tipsense.cli import app
from tipsense.deploy.estimator import TipEstimator
from tipsense.deploy.live.buffers import LatestSlot
from tipsense.deploy.live.loop import run_live
from tipsense.deploy.live.sinks import parse_udp
from tipsense.deploy.live.sources import GstSource
from tipsense.errors import InputError, TipsenseError

N = 24


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return encode_clip(tmp_path_factory.mktemp("live") / "cam0.mp4", moving_frames(N), t0=0.5)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_model_folder(tmp_path_factory.mktemp("live_model") / "run", moving_frames(8))


def read_jsonl(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_fast_file_writes_one_json_line_per_frame(run, clip, capsys):
    stats = run_live(run, str(clip), out="-", fast=True)
    recs = read_jsonl(capsys.readouterr().out)
    assert stats["frames"] == N and stats["dropped"] == 0 and stats["corrupt"] == 0
    assert len(recs) == N
    assert [r["frame"] for r in recs] == list(range(N))
    assert all(set(r) == {"t", "frame", "x", "y", "z", "latency_ms"} for r in recs)
    np.testing.assert_allclose([r["t"] for r in recs], 0.5 + np.arange(N) / FPS, atol=1e-4)
    # The records are the estimator's positions on the decoded frames.
    with TipEstimator.load(run) as est:
        ref = est.estimate_batch(decode_clip(clip))
    np.testing.assert_allclose([[r["x"], r["y"], r["z"]] for r in recs], ref, atol=1e-4)


def test_csv_and_jsonl_files(run, clip, tmp_path):
    csv, jsonl = tmp_path / "poses.csv", tmp_path / "poses.jsonl"
    stats = run_live(run, str(clip), out=[str(csv), str(jsonl)], fast=True)
    df = pd.read_csv(csv)
    assert list(df.columns) == ["t", "frame", "x", "y", "z", "latency_ms"]
    assert len(df) == N == stats["frames"]
    recs = read_jsonl(jsonl.read_text())
    np.testing.assert_allclose(df[["x", "y", "z"]].to_numpy(), [[r["x"], r["y"], r["z"]] for r in recs])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv", "poses.jsonl"]


def test_slow_estimator_drops_stale_frames_and_counts_them(run, clip, capsys):
    def slow(xyz, t):  # a real estimator made really slow: ~4 camera periods per frame
        time.sleep(4 / FPS)
        return xyz

    stats = run_live(run, str(clip), out="-", postprocess=[slow])
    recs = read_jsonl(capsys.readouterr().out)
    assert stats["captured"] == N
    assert stats["frames"] + stats["dropped"] == N
    assert stats["dropped"] >= N // 2
    assert len(recs) == stats["frames"] >= 3
    idx = [r["frame"] for r in recs]
    assert idx == sorted(idx) and idx[0] == 0 and len(set(idx)) == len(idx)
    # Latest frame wins: consecutive estimated frames skip the stale ones in between.
    assert max(np.diff(idx)) >= 2
    # Played at its own rate: the run takes about the clip's duration.
    assert stats["seconds"] >= (N - 1) / FPS * 0.8


def test_udp_datagrams_reach_localhost(run, clip):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    port = rx.getsockname()[1]
    try:
        stats = run_live(run, str(clip), out=f"udp://127.0.0.1:{port}", fast=True)
        got = [json.loads(rx.recv(65536)) for _ in range(stats["frames"])]
    finally:
        rx.close()
    assert [g["frame"] for g in got] == list(range(N))
    assert all(np.isfinite([g["x"], g["y"], g["z"]]).all() for g in got)


def test_corrupt_frames_are_skipped_and_counted(run, clip, tmp_path, capsys):
    data = bytearray(clip.read_bytes())
    mid = len(data) // 2
    # 3000 bytes: the H.264 decoder conceals a 400-byte hole in this clip, and a concealed frame
    # decodes without an error
    data[mid : mid + 3000] = np.random.default_rng(1).integers(0, 255, 3000, dtype=np.uint8).tobytes()
    bad = tmp_path / "damaged.mp4"
    bad.write_bytes(bytes(data))
    stats = run_live(run, str(bad), out="-", fast=True)
    recs = read_jsonl(capsys.readouterr().out)
    assert stats["corrupt"] >= 1
    assert len(recs) == stats["frames"] >= N // 2
    assert stats["frames"] + stats["corrupt"] <= N + 1


def test_bad_inputs_are_clear_errors(run, clip, tmp_path):
    with pytest.raises(InputError, match="no such video file"):
        run_live(run, str(tmp_path / "missing.mp4"))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 1000)
    with pytest.raises(InputError, match="junk.mp4"):
        run_live(run, str(junk))
    with pytest.raises(InputError, match="/dev/video99"):
        run_live(run, "/dev/video99")
    # Tests never send traffic (a DNS query included) anywhere but 127.0.0.1: an over-long label is
    # refused before any lookup.
    with pytest.raises(TipsenseError, match="is not a valid host name"):
        run_live(run, str(clip), out=f"udp://{'a' * 64}.invalid:9999")
    with pytest.raises(TipsenseError, match="udp://HOST:PORT"):
        parse_udp("udp://localhost")
    assert parse_udp("udp://[::1]:5005") == ("::1", 5005)
    with pytest.raises(TipsenseError, match="width"):
        GstSource("videotestsrc ! videoconvert")
    jetson = GstSource("nvarguscamerasrc ! video/x-raw(memory:NVMM),width=480,height=360,framerate=30/1 ! nvvidconv")
    assert (jetson.width, jetson.height) == (480, 360)
    assert jetson.pipeline.endswith("! videoconvert ! video/x-raw,format=RGB,width=480,height=360 ! fdsink fd=1")
    # A failed start leaves no output file behind.
    with pytest.raises(InputError):
        run_live(run, str(tmp_path / "missing.mp4"), out=str(tmp_path / "p.csv"))
    assert not list(tmp_path.glob("*p*.csv*"))


@pytest.mark.skipif(shutil.which("gst-launch-1.0") is not None, reason="GStreamer is installed here")
def test_missing_gstreamer_is_a_clear_error(run):
    with pytest.raises(TipsenseError, match="gst-launch-1.0 not found"):
        run_live(run, "videotestsrc ! video/x-raw,width=160,height=120")


def test_cli_run_bad_model_folder_exits_non_zero(clip, tmp_path):
    (tmp_path / "m").mkdir()
    r = CliRunner().invoke(app, ["run", "--model", str(tmp_path / "m"), "--source", str(clip)])
    assert r.exit_code == 2 and "model.json" in r.output


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])  # Ctrl-C, or a service manager's stop
def test_cli_ctrl_c_flushes_and_exits_zero(run, tmp_path, sig):
    # 40 frames one second apart: a file is played at its own rate, so the stream runs for 40 s
    # of wall time, far longer than any first inference on a loaded machine (the old 5 s clip at
    # 30 fps could play out, with every frame dropped, before the signal came: a flaky test).
    long_clip = encode_clip(tmp_path / "long.mp4", moving_frames(40), fps=1)
    out = tmp_path / "poses.csv"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(Path(sys.executable).parent / "tipsense"), "run", "--model", str(run), "--source", str(long_clip),
           "--out", "-", "--out", str(out), "--threads", "1"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    first = p.stdout.readline()  # the first pose: the stream is running, the next frame is 1 s away
    assert json.loads(first)["frame"] == 0
    p.send_signal(sig)
    rest, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    recs = read_jsonl(first + rest)
    stats = json.loads(err.strip().splitlines()[-1])["stats"]
    assert stats["interrupted"] and 0 < stats["frames"] < 40
    assert len(recs) == stats["frames"]
    assert len(pd.read_csv(out)) == stats["frames"]  # the file was flushed and renamed into place


def test_latest_slot_drop_and_block_modes():
    s = LatestSlot(drop=True)
    for i in range(5):
        s.put(i)
    assert s.get() == 4 and s.dropped == 4
    b = LatestSlot(drop=False)
    got = []

    def consume():
        while (x := b.get()) is not None:
            got.append(x)
            time.sleep(0.005)

    th = threading.Thread(target=consume)
    th.start()
    for i in range(20):
        b.put(i)
    time.sleep(0.05)
    b.close()
    th.join(5)
    assert got == list(range(20)) and b.dropped == 0


def test_raw_h264_takes_its_capture_times_from_the_pts_file(run, clip, tmp_path, capsys):
    # rpicam-vid --save-pts writes cam0.h264 (no timestamps inside) and cam0.pts beside it.
    import av

    raw = tmp_path / "cam0.h264"
    with av.open(str(clip)) as inp, av.open(str(raw), "w", format="h264") as out:
        s_out = out.add_stream_from_template(inp.streams.video[0])
        for pkt in inp.demux(inp.streams.video[0]):
            if pkt.dts is not None:
                pkt.stream = s_out
                out.mux(pkt)
    times_ms = 1000.0 + 33.368 * np.arange(N)
    (tmp_path / "cam0.pts").write_text("# timecode format v2\n" + "".join(f"{t:.3f}\n" for t in times_ms))
    stats = run_live(run, str(raw), out="-", fast=True)
    recs = read_jsonl(capsys.readouterr().out)
    assert stats["frames"] == N
    np.testing.assert_allclose([r["t"] for r in recs], times_ms / 1000.0, atol=1e-6)


def test_cli_run_stats_on_stderr_and_positions_on_stdout(run, clip):
    before = clip.read_bytes()
    r = CliRunner().invoke(app, ["run", "--model", str(run), "--source", str(clip), "--fast"])
    assert r.exit_code == 0, r.output
    # stdout holds the records and nothing else: a controller can parse every line
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["frame"] for x in lines] == list(range(N))
    # stderr's last line is the run's statistics, as one JSON object
    stats = json.loads(r.stderr.strip().splitlines()[-1])["stats"]
    assert (stats["source"], stats["frames"], stats["captured"], stats["dropped"], stats["corrupt"]) == (str(clip), N, N, 0, 0)
    assert stats["backend"] == "torch" and stats["interrupted"] is False
    assert not any(line.lstrip().startswith("{") for line in r.stderr.splitlines()[:-1])  # no records there
    assert clip.read_bytes() == before  # the input is never touched


@pytest.mark.slow
def test_run_on_simulated_video_tracks_the_truth(tmp_path_factory, tiny_study, tmp_path):
    from deploy_helpers import trained_run

    run = trained_run(tmp_path_factory, tiny_study)
    video = tiny_study / "s001" / "cam0.mp4"
    out = tmp_path / "poses.jsonl"
    r = CliRunner().invoke(app, ["run", "--model", str(run), "--source", str(video), "--fast", "--out", str(out)])
    assert r.exit_code == 0, r.output
    recs = pd.DataFrame(read_jsonl(out.read_text()))
    truth = pd.read_csv(tiny_study / "s001" / "truth" / "frames.csv")
    truth = truth[truth["camera"] == "cam0"].set_index("frame_index")
    assert list(recs["frame"]) == list(truth.index)  # one line per frame, in order
    # The rig's (and simulator's) pts are stamped in whole milliseconds; truth keeps the exact time.
    np.testing.assert_allclose(recs["t"], truth["t"], atol=1e-3)
    flash = json.loads((tiny_study / "s001" / "truth" / "truth.json").read_text())["flash"]
    keep = ((recs["t"] < flash["on_host_s"] - 0.1) | (recs["t"] > flash["off_host_s"] + 0.1)).to_numpy()
    got = recs.loc[keep, ["x", "y", "z"]].to_numpy()
    want = truth.loc[recs.loc[keep, "frame"], ["x", "y", "z"]].to_numpy()
    assert keep.sum() > 50
    assert np.corrcoef(got[:, 0], want[:, 0])[0, 1] > 0.95
    rmse = np.sqrt(np.mean((got - want) ** 2, axis=0))
    assert rmse[0] < 0.3 * want[:, 0].std() and rmse[2] < 0.5 * want[:, 2].std()


def camera_paced(source_class):
    """``source_class`` delivering its frames at FPS, as a camera does, instead of as fast as the
    file decodes: a file decoded flat out on one core leaves the estimator a frame in ten, and the
    tests below would wait through a reopen for every few frames."""

    class Paced(source_class):
        def frames(self):
            for fr in super().frames():
                time.sleep(1 / FPS)
                yield fr

    return Paced


def test_unplugged_device_error_counts_as_a_lost_camera(run, clip, capsys):
    from tipsense.deploy.live.sources import _AvSource

    class Unplugged(camera_paced(_AvSource)):
        """The real decoder; after 5 frames, the error PyAV raises when a V4L2 device is pulled."""

        pulled = False

        def frames(self):
            for k, fr in enumerate(super().frames()):
                if k == 5 and not self.pulled:
                    self.pulled = True
                    raise OSError(19, "No such device")
                yield fr

    src = Unplugged(str(clip), live=True)
    src.open()
    stats = run_live(run, src, out="-", max_frames=N + 5, reopen_s=2.0)
    assert stats["reopened"] >= 1 and stats["frames"] == N + 5
    assert len(read_jsonl(capsys.readouterr().out)) == N + 5


def test_lost_camera_is_reopened_then_given_up(run, clip, tmp_path, capsys):
    from tipsense.deploy.live.sources import _AvSource

    # A live source whose stream ends is a camera that went away: it must be reopened.
    cam = tmp_path / "cam.mp4"
    shutil.copy(clip, cam)
    src = camera_paced(_AvSource)(str(cam), live=True)
    src.open()
    stats = run_live(run, src, out="-", max_frames=2 * N + 3, reopen_s=2.0)
    assert stats["reopened"] >= 2 and stats["frames"] == 2 * N + 3
    assert len(read_jsonl(capsys.readouterr().out)) == 2 * N + 3

    # A camera that does not come back: a clear error once reopen_s has passed.
    src = _AvSource(str(cam), live=True)
    src.open()
    cam.unlink()
    with pytest.raises(TipsenseError, match=r"^camera lost and not back within 0.5 s: "):
        run_live(run, src, out="-", reopen_s=0.5)
