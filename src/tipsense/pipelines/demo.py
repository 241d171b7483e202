"""`tipsense demo`: the whole chain on the digital twin, for a newcomer to watch and judge.

simulate a study (base marker on, free and loaded takes) -> prepare -> train TipNet (the default)
and SimpleCNN (the seed's recipe) on one trajectory split -> evaluate both (+ the mean, servo,
servo-history and werner baselines, on the same split) -> export TipNet to ONNX -> run the live
estimator over an unseen test trajectory's two videos and servo log -> benchmark both networks ->
report.md / report.html with an annotated video. Sized for a few minutes on a 2-core machine.
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch
from rich.console import Console

from ..cpu import usable_cores
from ..deploy.bench import run_bench
from ..deploy.export import export_onnx
from ..deploy.live.loop import run_live
from ..errors import OutputExistsError, TipsenseError
from ..learn.baselines import BASELINES, evaluate_baseline
from ..learn.evaluate import predict_dataset
from ..learn.metrics import position_metrics, prediction_metrics
from ..learn.train import resolve_device, train
from ..models import read_model_meta
from ..prepare.build import prepare_dataset
from ..report.annotate import write_annotated_video
from ..report.demo_report import write_demo_report
from ..report.report import write_report
from ..sim.study import simulate_study
from .background import BackgroundJob, torch_threads


@dataclass
class DemoConfig:
    trajectories: int = 10
    seconds: float = 12.0
    size: tuple[int, int] = (480, 360)
    # TipNet's maximum (early stopping on the validation split). 12, not train's 30 or the accuracy
    # benchmark's 20: the SimpleCNN-sized trunk made each epoch 2x dearer, and on the demo's study 12
    # epochs gave 90.0 mm² where 20 gave 88.5, in 105 s of training instead of 187
    epochs: int = 12
    simplecnn_epochs: int = 8  # the seed's network costs ~20x more per sample: fewer epochs keep the demo short
    # The seed stops on the validation error; its network overfits the few training takes within a
    # couple of epochs (best epoch 2 of 8 on the demo's study), and the epochs after it only cost time.
    simplecnn_patience: int = 3
    conditions: tuple[str, ...] = ("free", "contact", "payload", "push")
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
    timings: dict[str, float] = {}
    started = time.perf_counter()
    total = 8

    t0 = _step(console, 1, total, f"simulating {cfg.trajectories} takes of {cfg.seconds:g} s at {cfg.size[0]}x{cfg.size[1]}"
                                  f" ({', '.join(cfg.conditions)})")
    study = out / "study"
    sessions = simulate_study(study, trajectories=cfg.trajectories, seconds=cfg.seconds, marker=True, seed=cfg.seed,
                              size=cfg.size, conditions=cfg.conditions, workers=None)
    timings["simulate"] = time.perf_counter() - t0

    t0 = _step(console, 2, total, "preparing the dataset (flash sync, cleaning, labels, frame caches)")
    dataset = out / "dataset"
    prep = prepare_dataset(sessions, dataset)
    timings["prepare"] = time.perf_counter() - t0

    t0 = _step(console, 3, total, f"training TipNet (both cameras, servo, recent past; {cfg.epochs} epochs max) "
                                  f"and SimpleCNN (seed recipe, up to {cfg.simplecnn_epochs} epochs) on one trajectory split")
    run, run_seed = out / "run", out / "run_simplecnn"
    predictions, metrics = {}, {}

    def judge_on_test(name: str, folder: Path, frame_predictions: pd.DataFrame) -> None:
        predictions[name] = frame_predictions
        metrics[name] = prediction_metrics(frame_predictions, split="test")
        write_report(folder, frame_predictions, metrics[name], read_model_meta(folder))

    with SimpleCNNTraining(dataset, run_seed, cfg, console) as simplecnn:
        with torch_threads(simplecnn.threads_here):
            train(dataset, run, model="tipnet", split="trajectory", epochs=cfg.epochs, patience=6, seed=cfg.seed,
                  device=cfg.device)
            timings["train_tipnet"] = time.perf_counter() - t0

            # TipNet is judged while SimpleCNN may still be training beside; the baselines are fitted
            # there once it is done, where a core would otherwise wait for TipNet.
            t0 = _step(console, 4, total, "evaluating on the unseen test trajectories, with baselines")
            judge_on_test("TipNet", run, predict_dataset(run, dataset))
            split = json.loads((run / "split.json").read_text())
        wait_started = time.perf_counter()
        judged = simplecnn.wait()
        waited = time.perf_counter() - wait_started
    if judged["split"] != split:  # the baselines must be judged on exactly the networks' split
        raise TipsenseError(f"SimpleCNN's split ({run_seed / 'split.json'}) is not TipNet's ({run / 'split.json'})")
    timings["train_simplecnn"] = judged["train_seconds"]
    baselines = judged["baselines"]
    judge_on_test("SimpleCNN", run_seed, judged["predictions"])
    timings["evaluate"] = time.perf_counter() - t0 - waited  # the evaluation's own time, not the wait

    t0 = _step(console, 5, total, "exporting TipNet to ONNX")
    onnx_path = export_onnx(run, out / "model.onnx")
    timings["export"] = time.perf_counter() - t0

    t0 = _step(console, 6, total, "running the live estimator over a test trajectory's two videos and servo log")
    test_traj = sorted(split["test"])[0]
    session_dir = study / test_traj
    live_out = out / "live.jsonl"
    live_stats = run_live(onnx_path, [str(session_dir / "cam0.mp4"), str(session_dir / "cam1.mp4")],
                          servo=str(session_dir / "servo.csv"), out=str(live_out), fast=True)
    live_track = _live_vs_truth(live_out, session_dir)
    timings["live"] = time.perf_counter() - t0

    t0 = _step(console, 7, total, "benchmarking decoded frames -> pose for both networks")
    # on the test take's own two videos (the bench would otherwise simulate a clip of its own, 10 s)
    bench = run_bench(models=[str(run), str(run_seed)], backends=["onnxruntime", "torch"], threads=[1],
                      n_frames=cfg.bench_frames, clip=session_dir / "cam0.mp4")
    timings["bench"] = time.perf_counter() - t0

    t0 = _step(console, 8, total, "writing the report and the annotated video")

    tip_pred = predictions["TipNet"]
    test_pred = tip_pred[(tip_pred["trajectory"] == test_traj) & (tip_pred["camera"] == "cam0")]
    video = write_annotated_video(session_dir / "cam0.mp4", test_pred, out / "test_trajectory.mp4")
    timings["report"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - started

    summary = {
        "out": str(out),
        "study": {"trajectories": cfg.trajectories, "seconds": cfg.seconds, "size": list(cfg.size)},
        "prepare": prep,
        "metrics": metrics["TipNet"],
        "networks": metrics,
        "baselines": baselines,
        "live": {**live_stats, **live_track["summary"], "trajectory": test_traj},
        "bench": bench,
        "timings_s": timings,
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
    }
    report_md, report_html = write_demo_report(out, summary, live=live_track["frame"], video=video,
                                               predictions=predictions)
    summary["report"] = {"markdown": str(report_md), "html": str(report_html)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def train_and_judge_simplecnn(dataset: Path, out: Path, **train_kwargs) -> dict:
    """SimpleCNN trained into ``out``, its test takes predicted, and the baselines fitted and judged
    on its split (the networks' split: both draw it from the dataset and the seed)."""
    started = time.perf_counter()
    summary = train(dataset, out, **train_kwargs)
    train_seconds = time.perf_counter() - started
    split = json.loads((out / "split.json").read_text())
    baselines = {name: evaluate_baseline(name, dataset, split=split, seed=train_kwargs["seed"]) for name in BASELINES}
    return {"summary": summary, "train_seconds": train_seconds, "split": split,
            "predictions": predict_dataset(out, dataset), "baselines": baselines}


class SimpleCNNTraining:
    """SimpleCNN's training (the seed's recipe) into ``out``, its test predictions and the
    baselines, for the demo to judge beside TipNet (``train_and_judge_simplecnn``).

    On a CPU of two cores or more it runs in a spawned process (silent) on half the cores from
    the start of the ``with`` block, while TipNet trains and is judged here on the rest
    (``threads_here``). On the demo's study this took 232 s in all, where the two trainings one
    after the other on both cores took 268 s: neither network keeps a second thread fully busy,
    and TipNet's evaluation fills the time SimpleCNN still needs. SimpleCNN's training is the
    shorter (96 s against TipNet's 130 there), so the baselines (10 s) are fitted in its process
    once it is done. One thread instead of two rounds floats otherwise, which moved both
    networks' test MSE by 7-10 % there. Elsewhere (a GPU, one core) it all runs in turn, when
    ``wait`` is called, which returns ``train_and_judge_simplecnn``'s dict."""

    def __init__(self, dataset: Path, out: Path, cfg: DemoConfig, console: Console):
        self.console = console
        self.args = (dataset, out)
        self.kwargs = dict(model="simplecnn", split="trajectory", jitter=0.2, normalize=True,
                           epochs=cfg.simplecnn_epochs, patience=cfg.simplecnn_patience, seed=cfg.seed, device=cfg.device)
        cores = usable_cores()
        beside = resolve_device(cfg.device).type == "cpu" and cores >= 2
        self.job = BackgroundJob("training SimpleCNN", train_and_judge_simplecnn, *self.args, threads=cores // 2,
                                 progress=False, **self.kwargs) if beside else None
        self.threads_here = cores - cores // 2 if beside else torch.get_num_threads()
        self.cores = cores

    def __enter__(self) -> SimpleCNNTraining:
        if self.job is not None:
            self.job.__enter__()
            self.console.print(f"SimpleCNN trains beside TipNet, in its own process on {self.cores // 2} of "
                               f"{self.cores} cores")
        return self

    def __exit__(self, *exc) -> None:
        if self.job is not None:
            self.job.__exit__(*exc)

    def wait(self) -> dict:
        if self.job is None:
            return train_and_judge_simplecnn(*self.args, **self.kwargs)
        with self.console.status("SimpleCNN (and the baselines) still running beside"):
            judged, _ = self.job.result()
        summary = judged["summary"]
        self.console.print(f"SimpleCNN: best epoch {summary['best_epoch']} of {summary['epochs_run']}, "
                           f"trained in {judged['train_seconds']:.0f} s")
        return judged


def _live_vs_truth(live_jsonl: Path, session_dir: Path) -> dict:
    """Join the live estimator's output with the simulator's truth for the same frames; summarise
    the error after the sync flash, which frames the estimator flagged, and how often the truth
    lies inside its 95 % band."""
    rows = [json.loads(line) for line in live_jsonl.read_text().splitlines() if line.strip()]
    if not rows:
        raise TipsenseError(f"{live_jsonl}: the live run wrote no poses")
    live = _with_sigma_columns(pd.DataFrame(rows))
    truth = pd.read_csv(session_dir / "truth" / "frames.csv")
    truth = truth[truth["camera"] == "cam0"][["frame_index", "t", "x", "y", "z"]]
    joined = live.rename(columns={"x": "px", "y": "py", "z": "pz", "t": "t_live"}).merge(
        truth, left_on="frame", right_on="frame_index", how="inner"
    )
    # The first second holds the sync flash: the estimator's answer there is meaningless.
    take = json.loads((session_dir / "truth" / "truth.json").read_text())
    flash = take["flash"]
    joined["flash"] = (joined["t"] + 0.05 >= flash["on_host_s"]) & (joined["t"] <= flash["off_host_s"] + 0.1)
    # Frames exposed wholly under the flood light (the window above also holds its half-lit edges).
    exposure = take["session"]["exposure_s"]["cam0"]
    joined["fully_lit"] = (joined["t"] >= flash["on_host_s"]) & (joined["t"] + exposure <= flash["off_host_s"])
    settled = joined[joined["t"] > flash["off_host_s"] + 0.1]
    if settled.empty:
        raise TipsenseError(f"{live_jsonl}: no live pose after the sync flash to compare with the truth")
    euclid = position_metrics(settled[["x", "y", "z"]].to_numpy(), settled[["px", "py", "pz"]].to_numpy())["euclid_mm"]
    return {
        "frame": joined,
        "summary": {"tracked_frames": int(len(settled)), "euclid_mm_mean": euclid["mean"], "euclid_mm_p95": euclid["p95"],
                    **_flag_summary(joined, settled), **_band_summary(settled)},
    }


def _with_sigma_columns(live: pd.DataFrame) -> pd.DataFrame:
    """``sigma_mm`` lists (null for a model that gives none) as columns sx, sy, sz (NaN where absent)."""
    if "sigma_mm" not in live:
        return live
    sigma = [s if isinstance(s, list) and len(s) == 3 else [float("nan")] * 3 for s in live.pop("sigma_mm")]
    live[["sx", "sy", "sz"]] = pd.DataFrame(sigma, index=live.index, dtype=float)
    return live


def _flag_summary(joined: pd.DataFrame, settled: pd.DataFrame) -> dict:
    """Flagged (valid false) frames by reason, the share of the frames wholly lit by the sync flash
    that were flagged, and how many frames after it were flagged. Empty for a model that flags
    nothing (no ``valid`` field)."""
    if "valid" not in joined:
        return {}
    flagged = ~joined["valid"].astype(bool)
    in_flash = joined["fully_lit"].to_numpy()
    return {
        "flagged_by_reason": {str(k): int(v) for k, v in joined.loc[flagged, "reason"].value_counts().sort_index().items()},
        "flash_flagged_share": float(flagged[in_flash].mean()) if in_flash.any() else None,
        "settled_flagged": int((~settled["valid"].astype(bool)).sum()),
    }


def _band_summary(settled: pd.DataFrame) -> dict:
    """The share of (frame, axis) pairs after the flash whose truth lies within estimate ± 1.96 sigma
    (overall and per axis), as evaluate's coverage counts it. Empty without sigma."""
    if "sx" not in settled:
        return {}
    rows = settled[settled[["sx", "sy", "sz"]].notna().all(axis=1)]
    if rows.empty:
        return {}
    inside = {axis: (rows[axis] - rows["p" + axis]).abs() <= 1.96 * rows["s" + axis] for axis in "xyz"}
    return {"inside_95_band": float(pd.concat(list(inside.values())).mean()),
            "inside_95_band_by_axis": {axis: float(v.mean()) for axis, v in inside.items()}}
