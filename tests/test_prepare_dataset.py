"""`tipsense prepare` on simulated sessions, checked against their truth/, and on damaged copies."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from tipsense.commands import app
from tipsense.io.video import open_video
from tipsense.prepare.reduce import resize_frame

SIZE = (64, 48)


@pytest.fixture(scope="module")
def prepared(tiny_study, tmp_path_factory) -> Path:
    from tipsense.prepare.build import prepare_dataset

    out = tmp_path_factory.mktemp("prep") / "ds"
    prepare_dataset([tiny_study], out, size=SIZE, progress=False)
    return out


def _truth(study: Path, sid: str):
    return json.loads((study / sid / "truth" / "truth.json").read_text())


def test_layout_and_schema(prepared, tiny_study):
    info = json.loads((prepared / "meta" / "info.json").read_text())
    assert info["schema"] == "tipsense.dataset/1"
    assert info["trajectories"] == ["s000", "s001", "s002"]
    fr = pd.read_parquet(prepared / "frames.parquet")
    for c in ["trajectory", "session", "camera", "frame_index", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "servo_deg", "valid", "invalid_reason", "cache_index"]:
        assert c in fr.columns
    assert (fr["cache_index"].to_numpy() == np.arange(len(fr))).all()
    assert fr.equals(fr.sort_values(["trajectory", "camera", "frame_index"]).reset_index(drop=True))
    images = np.load(prepared / "cache" / "images.npy", mmap_mode="r")
    assert images.shape == (len(fr), SIZE[1], SIZE[0], 3) and images.dtype == np.uint8
    assert info["frames"]["total"] == len(fr) and info["frames"]["valid"] == int(fr["valid"].sum())
    assert hashlib.sha256((prepared / "frames.parquet").read_bytes()).hexdigest() == info["fingerprint"]
    for sid in info["trajectories"]:
        d = prepared / "trajectories" / sid
        assert (d / "cam0.mp4").is_file() and (d / "cam1.mp4").is_file()
        labels = pd.read_csv(d / f"{sid}.csv")
        assert list(labels.columns) == ["frame_index", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "valid"]
        # The remuxed video holds the same frames at the same times (no re-encode).
        src = [t for _, t, _ in open_video(tiny_study / sid / "cam0.mp4").frames(fmt="gray")]
        dst = [t for _, t, _ in open_video(d / "cam0.mp4").frames(fmt="gray")]
        assert np.allclose(src, dst, atol=1e-6)
        assert len(labels) == len(src)


def test_cache_is_exactly_resize_frame_of_decoded_frames(prepared, tiny_study):
    fr = pd.read_parquet(prepared / "frames.parquet")
    images = np.load(prepared / "cache" / "images.npy", mmap_mode="r")
    rows = fr[(fr.trajectory == "s001") & (fr.camera == "cam1")]
    for i, _, rgb in open_video(tiny_study / "s001" / "cam1.mp4"):
        if i % 37 == 0:
            ci = int(rows.loc[rows.frame_index == i, "cache_index"].iloc[0])
            assert np.array_equal(images[ci], resize_frame(rgb, SIZE))


def test_clock_offset_within_5_ms(prepared, tiny_study):
    info = json.loads((prepared / "meta" / "info.json").read_text())
    errs = {sid: s["sync"]["mocap_to_host_s"] - _truth(tiny_study, sid)["mocap_to_host_s"] for sid, s in info["sessions"].items()}
    assert max(abs(e) for e in errs.values()) < 0.005, errs


def test_labels_match_truth(prepared, tiny_study):
    fr = pd.read_parquet(prepared / "frames.parquet")
    sq = []
    for sid in ["s000", "s001", "s002"]:
        tf = pd.read_csv(tiny_study / sid / "truth" / "frames.csv")
        d = fr[(fr.trajectory == sid) & fr.valid].merge(tf, on=["camera", "frame_index"], suffixes=("", "_t"))
        sq.append(((d[["x", "y", "z"]].to_numpy() - d[["x_t", "y_t", "z_t"]].to_numpy()) ** 2).sum(axis=1))
        assert np.allclose(d["servo_deg"], d["servo_deg_t"], atol=1.0)
    rms = float(np.sqrt(np.concatenate(sq).mean()))
    assert rms < 0.2, rms


def test_invalid_frames_are_those_in_long_gaps_and_the_flash(prepared, tiny_study):
    """Expected set from mocap.csv's empty cells (runs of 2+ samples) and the true clock."""
    from tipsense.io.motive import read_motive

    fr = pd.read_parquet(prepared / "frames.parquet")
    info = json.loads((prepared / "meta" / "info.json").read_text())
    for sid in ["s000", "s001", "s002"]:
        truth = _truth(tiny_study, sid)
        off = truth["mocap_to_host_s"]
        err = abs(info["sessions"][sid]["sync"]["mocap_to_host_s"] - off)
        tip = read_motive(tiny_study / sid / "mocap.csv").rigid_bodies["tip"]
        t_m = tip["t"].to_numpy()
        lost = tip["x"].isna().to_numpy()
        gaps = []
        i = 0
        while i < lost.size:
            if lost[i]:
                j = i
                while j < lost.size and lost[j]:
                    j += 1
                if j - i >= 2 or i == 0 or j == lost.size:
                    gaps.append((t_m[i - 1] if i > 0 else -np.inf, t_m[j] if j < lost.size else np.inf))
                i = j
            else:
                i += 1
        cam0 = json.loads((tiny_study / sid / "session.json").read_text())["cameras"]["cam0"]
        # a rolling shutter's last row starts its exposure readout_s after the first: a frame saw the
        # flash if any of its rows did
        exposure, readout = cam0["exposure_s"], cam0.get("readout_s", 0.0)
        on, offh = truth["flash"]["on_host_s"], truth["flash"]["off_host_s"]
        d = fr[fr.trajectory == sid]
        tm = d["t"].to_numpy() - off
        expect = np.zeros(len(d), dtype=bool)
        ambiguous = np.zeros(len(d), dtype=bool)
        for a, b in gaps:
            expect |= (tm > a) & (tm < b)
            ambiguous |= (np.abs(tm - a) <= err + 1e-4) | (np.abs(tm - b) <= err + 1e-4)
        expect |= (tm < t_m[0]) | (tm > t_m[-1])
        t = d["t"].to_numpy()
        rows = t[:, None] + readout * np.linspace(0.0, 1.0, 33)[None, :]
        overlap = (np.clip(np.minimum(rows + exposure, offh) - np.maximum(rows, on), 0, None) / exposure).mean(axis=1)
        expect |= overlap > 0
        ambiguous |= (overlap > 0) & (overlap < 0.02)  # a barely lit frame (its last rows' share) can pass for dark
        got = ~d["valid"].to_numpy()
        wrong = (got != expect) & ~ambiguous
        assert not wrong.any(), d.loc[wrong, ["camera", "frame_index", "t", "invalid_reason"]]
        assert set(d.loc[~d.valid, "invalid_reason"]) <= {"gap", "flash", "outside"}
        assert (d.loc[d.valid, "invalid_reason"] == "").all()


def test_rerun_gives_identical_dataset(prepared, tiny_study, tmp_path):
    from tipsense.prepare.build import prepare_dataset

    again = tmp_path / "again"
    prepare_dataset([tiny_study], again, size=SIZE, progress=False)
    for rel in ["frames.parquet", "cache/images.npy", "trajectories/s000/cam0.mp4", "trajectories/s002/s002.csv"]:
        assert (again / rel).read_bytes() == (prepared / rel).read_bytes(), rel


def test_luma_cache_at_another_factor(prepared, tiny_study, tmp_path):
    """An experiment's dataset with TipNet's luma reduced by 2 instead of 4: at 80x60 each row is what
    the live estimator computes from the decoded frame, info.json says so, and every label is the
    default's."""
    from deploy_helpers import luma_clip

    from tipsense.prepare.build import prepare_dataset

    finer = tmp_path / "luma2"
    prepare_dataset([tiny_study], finer, size=SIZE, progress=False, luma_factor=2)
    info = json.loads((finer / "meta" / "info.json").read_text())
    assert info["luma_size"] == {"width": 80, "height": 60, "factor": 2, "resize": "box-mean-luma"}
    assert json.loads((prepared / "meta" / "info.json").read_text())["luma_size"]["factor"] == 4
    assert (finer / "frames.parquet").read_bytes() == (prepared / "frames.parquet").read_bytes()
    fr = pd.read_parquet(finer / "frames.parquet")
    luma = np.load(finer / "cache" / "luma.npy", mmap_mode="r")
    rows = fr[(fr.trajectory == "s002") & (fr.camera == "cam0")].sort_values("frame_index")
    live = luma_clip(tiny_study / "s002" / "cam0.mp4", (80, 60))
    assert len(live) == len(rows)
    np.testing.assert_array_equal(luma[rows["cache_index"].to_numpy()], live[rows["frame_index"].to_numpy()])


def test_duplicate_session_names_get_unique_trajectory_ids(tiny_study, tmp_path):
    from tipsense.prepare.build import prepare_dataset

    other = tmp_path / "copy" / "s000"
    shutil.copytree(tiny_study / "s000", other)
    summary = prepare_dataset([tiny_study / "s000", other], tmp_path / "ds", size=(32, 32), offset=None, progress=False)
    assert summary["trajectories"] == ["s000", "s000-2"]


# ---------------------------------------------------------------------------------------------
# Bad input: a damaged copy of a simulated session; the CLI must fail cleanly.


def _hashes(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _run_bad(session: Path, out: Path, *extra):
    before = _hashes(session)
    res = CliRunner().invoke(app, ["prepare", str(session), "--out", str(out), "--size", "32x32", "--no-progress", *extra])
    assert res.exit_code == 2, res.output  # a user error (tipsense.errors), not a crash
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))  # no temporary leftovers either
    assert _hashes(session) == before
    return res.output


@pytest.fixture
def session_copy(tiny_study, tmp_path) -> Path:
    dst = tmp_path / "sess"
    shutil.copytree(tiny_study / "s001", dst, ignore=shutil.ignore_patterns("truth"))
    return dst


def _mocap_lines(session: Path) -> list[str]:
    return (session / "mocap.csv").read_text().splitlines(keepends=True)


def test_truncated_video(session_copy, tmp_path):
    p = session_copy / "cam0.mp4"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    msg = _run_bad(session_copy, tmp_path / "out")
    assert msg.strip().splitlines()[-1] == (f"error: {p}: not a readable video (Invalid data found when processing "
                                            "input): truncated, damaged or not a video")


def test_not_a_motive_csv(session_copy, tmp_path):
    (session_copy / "mocap.csv").write_text("a,b,c\n1,2,3\n")
    msg = _run_bad(session_copy, tmp_path / "out")
    assert "mocap.csv" in msg


def test_missing_rigid_body(session_copy, tmp_path):
    msg = _run_bad(session_copy, tmp_path / "out", "--tip", "finger")
    assert "mocap.csv" in msg and "finger" in msg


def test_header_only_csv(session_copy, tmp_path):
    lines = _mocap_lines(session_copy)
    (session_copy / "mocap.csv").write_text("".join(lines[:7]))
    msg = _run_bad(session_copy, tmp_path / "out")
    assert "mocap.csv" in msg


def test_non_monotonic_time(session_copy, tmp_path):
    lines = _mocap_lines(session_copy)
    lines[200], lines[201] = lines[201], lines[200]
    (session_copy / "mocap.csv").write_text("".join(lines))
    msg = _run_bad(session_copy, tmp_path / "out")
    assert "mocap.csv:20" in msg  # file and line


@pytest.mark.parametrize(
    "row, column, value",
    [(300, 6, "1e12"), (250, 7, "nan")],  # an absurd tip x; a NaN tip y
    ids=["absurd", "nan"],
)
def test_bad_value(session_copy, tmp_path, row, column, value):
    lines = _mocap_lines(session_copy)
    cells = lines[row].rstrip("\n").split(",")
    cells[column] = value
    lines[row] = ",".join(cells) + "\n"
    (session_copy / "mocap.csv").write_text("".join(lines))
    msg = _run_bad(session_copy, tmp_path / "out")
    assert f"mocap.csv:{row + 1}" in msg  # file and line


def test_pts_file_length_mismatch(session_copy, tmp_path):
    # Make cam0 a raw H.264 stream with a pts file that lists one timestamp too few.
    import av

    ts = [t for _, t, _ in open_video(session_copy / "cam0.mp4").frames(fmt="gray")]
    with av.open(str(session_copy / "cam0.mp4")) as inp, av.open(str(session_copy / "cam0.h264"), "w", format="h264") as out:
        s = out.add_stream_from_template(inp.streams.video[0])
        for pkt in inp.demux(inp.streams.video[0]):
            if pkt.size:
                pkt.stream = s
                out.mux(pkt)
    (session_copy / "cam0.pts").write_text("# timecode format v2\n" + "".join(f"{1000 * t:.3f}\n" for t in ts[:-1]))
    sj = json.loads((session_copy / "session.json").read_text())
    sj["cameras"]["cam0"] = {"video": "cam0.h264", "pts": "cam0.pts"}
    (session_copy / "session.json").write_text(json.dumps(sj))
    msg = _run_bad(session_copy, tmp_path / "out")
    assert "cam0" in msg and "frame" in msg


def test_missing_flash(session_copy, tmp_path):
    # Drop the blackout from the mocap: its empty cells are refilled with the next tracked pose.
    lines = _mocap_lines(session_copy)
    head, rows = lines[:7], lines[7:]
    df = pd.DataFrame([r.rstrip("\n").split(",") for r in rows]).replace("", np.nan).bfill().ffill()
    (session_copy / "mocap.csv").write_text("".join(head) + "".join(",".join(r) + "\n" for r in df.astype(str).values.tolist()))
    msg = _run_bad(session_copy, tmp_path / "out")
    assert "mocap.csv" in msg and "flash" in msg and "--offset" in msg


def test_existing_output_folder(session_copy, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    before = _hashes(session_copy)
    res = CliRunner().invoke(app, ["prepare", str(session_copy), "--out", str(out), "--no-progress"])
    assert res.exit_code == 2 and "already exists" in res.output
    assert (out / "keep.txt").read_text() == "mine" and _hashes(session_copy) == before


def test_cli_prints_summary(tiny_study, tmp_path):
    res = CliRunner().invoke(app, ["prepare", str(tiny_study / "s002"), "--out", str(tmp_path / "ds"), "--size", "32x32", "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    assert "offset" in res.output and "valid" in res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["frames"]["total"] > 0 and summary["sessions"]["s002"]["method"].startswith("flash")
