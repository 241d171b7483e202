"""The newcomer's verb: demo, the whole chain on the simulator with a report."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, parse_size, print_json, user_errors  # noqa: F401


@app.command()
@user_errors
def demo(
    out: Path = typer.Option(Path("demo"), "--out", help="Folder to create with the study, dataset, model, report."),
    trajectories: int = typer.Option(10, "--trajectories", min=5, help="Simulated takes (60/20/20 split by take)."),
    seconds: float = typer.Option(12.0, "--seconds", min=4.0, help="Length of each take, s."),
    size: str = typer.Option("480x360", "--size", help="Camera resolution WIDTHxHEIGHT."),
    epochs: int = typer.Option(12, "--epochs", min=1, help="Maximum training epochs (early stopping may end sooner)."),
    seed: int = typer.Option(0, "--seed", help="Random seed for the study and the training."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu or cuda."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object (last line)."),
):
    """The whole chain on the simulator: record, prepare, train, evaluate, export, run live, bench, report."""
    from rich.console import Console
    from rich.table import Table

    from ..demo import DemoConfig, run_demo

    cfg = DemoConfig(trajectories=trajectories, seconds=seconds, size=parse_size(size), epochs=epochs,
                     seed=seed, device=device)
    console = Console(stderr=True)
    summary = run_demo(out, cfg, console=console)
    m = summary["metrics"]
    table = Table(title="tipsense demo: SimpleCNN on unseen test trajectories")
    for col in ("", "x", "y", "z"):
        table.add_column(col, justify="right")
    table.add_row("RMSE (mm)", *(f"{m['rmse_mm'][a]:.3f}" for a in "xyz"))
    table.add_row("MSE (mm²)", *(f"{m['mse_mm2'][a]:.3f}" for a in "xyz"))
    console.print(table)
    ratio = summary["baselines"]["mean"]["mse_sum_mm2"] / max(m["mse_sum_mm2"], 1e-12)
    console.print(f"mean Euclidean error {m['euclid_mm']['mean']:.2f} mm (p95 {m['euclid_mm']['p95']:.2f} mm); "
                  f"{ratio:.1f}x lower MSE than the mean baseline")
    onnx1 = [r for r in summary["bench"]["results"] if r["backend"] == "onnxruntime" and r["threads"] == 1]
    if onnx1:
        console.print(f"latency (ONNX Runtime, 1 thread): {onnx1[0]['p50_ms']['total']:.2f} ms per frame end to end, "
                      f"{onnx1[0]['fps']:.0f} frames/s")
    lv = summary["live"]
    console.print(f"live run over {lv['trajectory']}: {lv['euclid_mm_mean']:.2f} mm mean error vs truth")
    console.print(f"total {summary['timings_s']['total']:.0f} s; report: {summary['report']['html']}")
    if as_json:
        print_json(summary)
