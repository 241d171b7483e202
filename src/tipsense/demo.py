"""`tipsense demo`: the whole chain on the digital twin, for a newcomer to watch and judge.

simulate a study (base marker on) -> prepare -> train SimpleCNN with the seed's recipe on a
trajectory split -> evaluate (+ the mean and werner baselines) -> export ONNX -> run the live
estimator over an unseen test trajectory's video -> benchmark -> report.md / report.html with an
annotated video. Sized to finish in under 10 minutes on a 2-core machine with no GPU.
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from rich.console import Console

from .errors import OutputExistsError, TipsenseError
from .metrics import position_metrics


@dataclass
class DemoConfig:
    trajectories: int = 10
    seconds: float = 12.0
    size: tuple[int, int] = (480, 360)
    epochs: int = 12
    seed: int = 0
    device: str = "auto"
    bench_frames: int = 150


def _fresh_folder(out: Path) -> Path:
    if out.exists():
        raise OutputExistsError(out)
    out.mkdir(parents=True)
    return out


def run_demo(out: str | Path, config: DemoConfig | None = None, *, console: Console | None = None) -> dict:
    """Run every stage into ``out`` (which must not exist) and return the printed summary.

    The stages write straight into their final folders, because later stages record the paths
    of earlier ones; if any stage fails, the whole ``out`` folder is removed again.
    """
    cfg = config or DemoConfig()
    console = console or Console(stderr=True)
    out = _fresh_folder(Path(out))
    try:
        return _run(out, cfg, console)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise


def _step(console: Console, n: int, total: int, text: str) -> float:
    console.rule(f"[bold]{n}/{total}[/bold] {text}")
    return time.perf_counter()


def _run(out: Path, cfg: DemoConfig, console: Console) -> dict:
    from .baselines import evaluate_baseline
    from .bench import run_bench
    from .evaluate import predict_dataset
    from .metrics import prediction_metrics
    from .models import read_model_meta
    from .report import write_report
    from .export import export_onnx
    from .live import run_live
    from .prepare.build import prepare_dataset
    from .sim.study import simulate_study
    from .train import train

    timings: dict[str, float] = {}
    started = time.perf_counter()
    total = 8

    t0 = _step(console, 1, total, f"simulating {cfg.trajectories} takes of {cfg.seconds:g} s at {cfg.size[0]}x{cfg.size[1]}")
    study = out / "study"
    sessions = simulate_study(
        study, trajectories=cfg.trajectories, seconds=cfg.seconds, marker=True, seed=cfg.seed, size=cfg.size
    )
    timings["simulate"] = time.perf_counter() - t0

    t0 = _step(console, 2, total, "preparing the dataset (flash sync, cleaning, labels, frame cache)")
    dataset = out / "dataset"
    prep = prepare_dataset(sessions, dataset)
    timings["prepare"] = time.perf_counter() - t0

    t0 = _step(console, 3, total, f"training SimpleCNN on a trajectory split ({cfg.epochs} epochs max)")
    run = out / "run"
    train(dataset, run, model="simplecnn", split="trajectory", jitter=0.2, normalize=True,
          epochs=cfg.epochs, seed=cfg.seed, device=cfg.device)
    timings["train"] = time.perf_counter() - t0

    t0 = _step(console, 4, total, "evaluating on the unseen test trajectories, with baselines")
    predictions = predict_dataset(run, dataset)
    metrics = prediction_metrics(predictions, split="test")
    write_report(run, predictions, metrics, read_model_meta(run))
    split = json.loads((run / "split.json").read_text())
    # The baselines are fitted and judged on exactly the model's split.
    baselines = {name: evaluate_baseline(name, dataset, split=split, seed=cfg.seed) for name in ("mean", "werner")}
    timings["evaluate"] = time.perf_counter() - t0

    t0 = _step(console, 5, total, "exporting to ONNX")
    onnx_path = export_onnx(run, out / "model.onnx")
    timings["export"] = time.perf_counter() - t0

    t0 = _step(console, 6, total, "running the live estimator over a test trajectory's video")
    test_traj = sorted(split["test"])[0]
    session_dir = study / test_traj
    live_out = out / "live.jsonl"
    live_stats = run_live(onnx_path, str(session_dir / "cam0.mp4"), out=str(live_out), fast=True)
    live_track = _live_vs_truth(live_out, session_dir)
    timings["live"] = time.perf_counter() - t0

    t0 = _step(console, 7, total, "benchmarking per-stage latency")
    bench = run_bench(models=[str(run)], backends=["torch", "onnxruntime"], threads=[1], n_frames=cfg.bench_frames)
    timings["bench"] = time.perf_counter() - t0

    t0 = _step(console, 8, total, "writing the report and the annotated video")
    from .annotate import write_annotated_video
    from .demo_report import write_demo_report

    test_pred = predictions[(predictions["trajectory"] == test_traj) & (predictions["camera"] == "cam0")]
    video = write_annotated_video(session_dir / "cam0.mp4", test_pred, out / "test_trajectory.mp4")
    timings["report"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - started

    summary = {
        "out": str(out),
        "study": {"trajectories": cfg.trajectories, "seconds": cfg.seconds, "size": list(cfg.size)},
        "prepare": prep,
        "metrics": metrics,
        "baselines": baselines,
        "live": {**live_stats, **live_track["summary"], "trajectory": test_traj},
        "bench": bench,
        "timings_s": timings,
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
    }
    report_md, report_html = write_demo_report(out, summary, live=live_track["frame"], video=video)
    summary["report"] = {"markdown": str(report_md), "html": str(report_html)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def _live_vs_truth(live_jsonl: Path, session_dir: Path) -> dict:
    """Join the live estimator's output with the simulator's truth for the same frames."""
    rows = [json.loads(line) for line in live_jsonl.read_text().splitlines() if line.strip()]
    if not rows:
        raise TipsenseError(f"{live_jsonl}: the live run wrote no poses")
    live = pd.DataFrame(rows)
    truth = pd.read_csv(session_dir / "truth" / "frames.csv")
    truth = truth[truth["camera"] == "cam0"][["frame_index", "t", "x", "y", "z"]]
    joined = live.rename(columns={"x": "px", "y": "py", "z": "pz", "t": "t_live"}).merge(
        truth, left_on="frame", right_on="frame_index", how="inner"
    )
    # The first second holds the sync flash: the estimator's answer there is meaningless.
    flash = json.loads((session_dir / "truth" / "truth.json").read_text())["flash"]
    joined["flash"] = (joined["t"] + 0.05 >= flash["on_host_s"]) & (joined["t"] <= flash["off_host_s"] + 0.1)
    settled = joined[joined["t"] > flash["off_host_s"] + 0.1]
    if settled.empty:
        raise TipsenseError(f"{live_jsonl}: no live pose after the sync flash to compare with the truth")
    euclid = position_metrics(settled[["x", "y", "z"]].to_numpy(), settled[["px", "py", "pz"]].to_numpy())["euclid_mm"]
    return {
        "frame": joined,
        "summary": {"tracked_frames": int(len(settled)), "euclid_mm_mean": euclid["mean"], "euclid_mm_p95": euclid["p95"]},
    }
