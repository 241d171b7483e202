"""Video reader: MP4/MKV timestamps from pts, raw H.264 with an rpicam/picamera2 pts file,
and clear errors for truncated or mismatched inputs. Test videos are made here with PyAV."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from tipsense.errors import InputError
from tipsense.io.video import open_video, probe_video, read_pts_file

W, H, FPS = 64, 48, 30


def frame_image(i: int) -> np.ndarray:
    # Flat grey levels that step per frame survive H.264 almost exactly: frame order is checkable.
    return np.full((H, W, 3), 20 + 10 * (i % 22), np.uint8)


def encode(path, n, *, fmt=None, t0=0.25, fps=FPS, options=None):
    c = av.open(str(path), "w", format=fmt, options=options or {})
    s = c.add_stream("libx264", rate=fps)
    s.width, s.height, s.pix_fmt = W, H, "yuv420p"
    s.time_base = s.codec_context.time_base = Fraction(1, 90000)  # else pts snap to 1/fps
    for i in range(n):
        f = av.VideoFrame.from_ndarray(frame_image(i), format="rgb24")
        f.pts = round((t0 + i / fps) * 90000)
        f.time_base = s.time_base
        for p in s.encode(f):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()
    return path


def write_pts(path, times_ms):
    path.write_text("# timecode format v2\n" + "".join(f"{t:.3f}\n" for t in times_ms))
    return path


@pytest.mark.parametrize("suffix", [".mp4", ".mkv"])
def test_container_timestamps_and_pixels(tmp_path, suffix):
    v = encode(tmp_path / f"cam0{suffix}", 12)
    info = probe_video(v)
    assert (info["codec"], info["width"], info["height"]) == ("h264", W, H)
    assert info["fps"] == pytest.approx(FPS)
    if suffix == ".mp4":
        assert info["frame_count"] == 12
    with open_video(v) as r:
        got = list(r)
    assert [i for i, _, _ in got] == list(range(12))
    # MKV stores ms; MP4 keeps the 1/90000 s pts exactly.
    np.testing.assert_allclose([t for _, t, _ in got], 0.25 + np.arange(12) / FPS, atol=6e-4 if suffix == ".mkv" else 1e-6)
    for i, _, img in got:
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        assert abs(float(img.mean()) - (20 + 10 * (i % 22))) < 3


def test_raw_h264_with_pts_file(tmp_path):
    v = encode(tmp_path / "cam1.h264", 10, fmt="h264")
    times = 1000.0 + np.arange(10) * 33.4
    write_pts(tmp_path / "cam1.pts", times)
    r = open_video(v)  # the .pts beside the .h264 is found
    assert r.frame_count == 10 and r.fps == pytest.approx(1000 / 33.4)
    got = list(r)
    np.testing.assert_allclose([t for _, t, _ in got], times / 1000)
    assert abs(float(got[7][2].mean()) - 90) < 3


def test_raw_h264_without_pts_is_an_error(tmp_path):
    v = encode(tmp_path / "cam1.h264", 5, fmt="h264")
    with pytest.raises(InputError, match=r"cam1\.h264: raw H\.264 has no timestamps"):
        open_video(v)


@pytest.mark.parametrize("n_pts", [8, 12])
def test_pts_count_mismatch_names_both_files(tmp_path, n_pts):
    v = encode(tmp_path / "cam1.h264", 10, fmt="h264")
    pts = write_pts(tmp_path / "other.pts", np.arange(n_pts) * 33.3)
    with pytest.raises(InputError, match=r"cam1\.h264.*frame \d+.*other\.pts|cam1\.h264: frame \d+: .*other\.pts"):
        list(open_video(v, pts))


def test_pts_file_errors(tmp_path):
    with pytest.raises(InputError, match=r"a\.pts:1: not a timecode file"):
        read_pts_file(write_pts_raw(tmp_path / "a.pts", "0\n33\n"))
    with pytest.raises(InputError, match=r"b\.pts:3: not a timestamp in ms: 'x'"):
        read_pts_file(write_pts_raw(tmp_path / "b.pts", "# timecode format v2\n0\nx\n"))
    with pytest.raises(InputError, match=r"c\.pts:4: timestamps must increase"):
        read_pts_file(write_pts_raw(tmp_path / "c.pts", "# timecode format v2\n0\n33\n20\n"))
    with pytest.raises(InputError, match=r"d\.pts:4: timestamps must increase"):  # a repeated time
        read_pts_file(write_pts_raw(tmp_path / "d.pts", "# timecode format v2\n0\n33\n33\n"))


def write_pts_raw(path, text):
    path.write_text(text)
    return path


def test_truncated_mp4(tmp_path):
    v = encode(tmp_path / "cam0.mp4", 30)
    data = v.read_bytes()
    bad = tmp_path / "cut.mp4"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.mp4"):
        list(open_video(bad))


def test_truncated_media_names_the_frame(tmp_path):
    # Index first (faststart), then the media cut short: the file opens, 60 frames are promised,
    # far fewer decode. The error must say where decoding stopped.
    v = encode(tmp_path / "cam0.mp4", 60, options={"movflags": "+faststart"})
    data = v.read_bytes()
    assert data.find(b"moov") < data.find(b"mdat")
    bad = tmp_path / "cut.mp4"
    bad.write_bytes(data[: len(data) * 2 // 3])
    r = open_video(bad)
    assert r.frame_count == 60
    with pytest.raises(InputError, match=r"cut\.mp4: frame (\d+): .*after \1 of 60 frames"):
        list(r)


def test_not_a_video(tmp_path):
    f = tmp_path / "cam0.mp4"
    f.write_text("hello")
    with pytest.raises(InputError, match=r"cam0\.mp4: not a readable video"):
        open_video(f)
    with pytest.raises(InputError, match="not found"):
        open_video(tmp_path / "nope.mp4")


def test_single_thread_decode_same_frames(tmp_path):
    v = encode(tmp_path / "cam0.mp4", 8)
    a = [img for _, _, img in open_video(v)]
    b = [img for _, _, img in open_video(v, threads=1)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and len(a) == len(b) == 8
