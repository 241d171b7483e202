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
    epochs: int = typer.Option(12, "--epochs", min=1, help="TipNet's maximum training epochs (early stopping may end sooner)."),
    simplecnn_epochs: int = typer.Option(8, "--simplecnn-epochs", min=1, help="SimpleCNN's training epochs (the seed's network, for comparison)."),
    conditions: str = typer.Option("free,contact,payload,push", "--conditions", help="Scenarios mixed over the takes."),
    seed: int = typer.Option(0, "--seed", help="Random seed for the study and the training."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu or cuda."),
    bench_frames: int = typer.Option(150, "--bench-frames", min=10, help="Frames the bench stage times per model and backend."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object (last line)."),
):
    """The whole chain on the simulator: record, prepare, train, evaluate, export, run live, bench, report."""
    from rich.console import Console
    from rich.table import Table

    from ..pipelines.demo import DemoConfig, run_demo

    cfg = DemoConfig(trajectories=trajectories, seconds=seconds, size=parse_size(size), epochs=epochs,
                     simplecnn_epochs=simplecnn_epochs, seed=seed, device=device, bench_frames=bench_frames,
                     conditions=tuple(c.strip() for c in conditions.split(",") if c.strip()))
    console = Console(stderr=True)
    summary = run_demo(out, cfg, console=console)
    table = Table(title="tipsense demo: unseen test trajectories (Euclidean MSE = sum over axes)")
    for col in ("", "MSE x (mm²)", "MSE y", "MSE z", "Euclidean MSE", "mean error (mm)", "p95 (mm)"):
        table.add_column(col, justify="right")
    rows = {**summary["networks"], **{f"baseline {k}": v for k, v in summary["baselines"].items()}}
    for name, m in rows.items():
        table.add_row(name, *(f"{m['mse_mm2'][a]:.3f}" for a in "xyz"), f"{m['mse_sum_mm2']:.2f}",
                      f"{m['euclid_mm']['mean']:.2f}", f"{m['euclid_mm']['p95']:.2f}")
    console.print(table)
    tip = summary["networks"]["TipNet"]
    if tip.get("orientation_deg"):
        console.print(f"TipNet orientation error {tip['orientation_deg']['mean']:.2f} deg mean "
                      f"(p95 {tip['orientation_deg']['p95']:.2f})")
    for r in summary["bench"]["results"]:
        p50 = r["p50_ms"]
        console.print(f"latency {Path(r['model']).name} ({r['backend']}, {r['threads']} thread): decoded frames -> pose "
                      f"{p50['total'] - p50['decode']:.2f} ms")
    lv = summary["live"]
    console.print(f"live run over {lv['trajectory']}: {lv['euclid_mm_mean']:.2f} mm mean error vs truth")
    console.print(f"total {summary['timings_s']['total']:.0f} s; report: {summary['report']['html']}")
    if as_json:
        print_json(summary)
