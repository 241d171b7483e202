"""The newcomer's path: `tipsense demo` runs the whole chain and leaves a report worth opening."""

from __future__ import annotations

import json

import av
import pytest
from typer.testing import CliRunner

from cores import ALL_CORES, on_all_cores
from tipsense.cli import app

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    with on_all_cores():  # as on a user's machine: SimpleCNN trains in its own process beside TipNet
        result = CliRunner().invoke(
            app,
            ["demo", "--out", str(out), "--trajectories", "5", "--seconds", "4", "--size", "96x72",
             "--epochs", "2", "--simplecnn-epochs", "1", "--bench-frames", "20", "--json"],
        )
    assert result.exit_code == 0, result.output
    if len(ALL_CORES) >= 2:
        assert "SimpleCNN trains beside TipNet" in result.output  # the path a machine of several cores takes
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    return out, summary


def test_demo_summary_holds_every_stage(demo_run):
    out, summary = demo_run
    m = summary["metrics"]
    assert m["split"] == "test" and m["n_frames"] > 0
    assert set(m["rmse_mm"]) == {"x", "y", "z"}
    assert {"mean", "servo", "servo-history", "werner"} <= set(summary["baselines"])
    assert set(summary["networks"]) == {"TipNet", "SimpleCNN"}
    assert "orientation_deg" in summary["networks"]["TipNet"]
    assert summary["live"]["frames"] > 0 and summary["live"]["tracked_frames"] > 0
    assert any(r["backend"] == "onnxruntime" for r in summary["bench"]["results"])
    for stage in ("simulate", "prepare", "train_tipnet", "train_simplecnn", "evaluate", "export", "live", "bench", "report"):
        assert summary["timings_s"][stage] >= 0
    assert (out / "model.onnx").is_file() and (out / "run" / "model.safetensors").is_file()
    assert (out / "run_simplecnn" / "model.safetensors").is_file()


def test_demo_report_is_self_contained_with_pictures(demo_run):
    out, _ = demo_run
    md = (out / "report.md").read_text()
    for section in ("Rig and study", "Accuracy on unseen trajectories", "Live estimator", "Latency per stage"):
        assert f"## {section}" in md
    video_line = next(line for line in md.splitlines() if "(test_trajectory.mp4)" in line)
    assert not video_line.startswith("!")  # linked: Markdown would show a video as a broken image
    for link in ("plots/sample_frames.png", "plots/live_tracking.png", "plots/error_vs_bend.png", "test_trajectory.mp4"):
        assert link in md and (out / link).is_file()
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4  # sample frames, eval plots, live plot
    assert "data:video/mp4;base64," in html
    assert 'src="plots/' not in html  # nothing links out of the file


def test_demo_annotated_video_covers_the_test_trajectory(demo_run):
    out, summary = demo_run
    with av.open(str(out / "test_trajectory.mp4")) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(stream))
        width = stream.codec_context.width
    assert frames > 10
    assert width > 96  # the camera frame plus the plot beside it
    live_lines = (out / "live.jsonl").read_text().splitlines()
    assert len(live_lines) == summary["live"]["frames"]


def test_demo_refuses_an_existing_folder(tmp_path):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = CliRunner().invoke(app, ["demo", "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert "already exists" in result.output
    assert (out / "keep.txt").read_text() == "mine"
