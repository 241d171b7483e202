"""Verbs of learning: train, evaluate, baseline, reproduce."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, print_json, user_errors  # noqa: F401


@app.command()
@user_errors
def train(
    dataset: Path = typer.Argument(..., help="Dataset folder written by `tipsense prepare`."),
    out: Path = typer.Option(..., "--out", help="Run folder to create (must not exist unless --resume)."),
    model: str = typer.Option("tipnet", help="Architecture: tipnet (the default: both cameras, servo angle, recent past, orientation), or the seed's simplecnn, simplecnn5, simplecnnmini."),
    split: str = typer.Option(None, help="trajectory (whole trajectories 60/20/20; the default), frame (random frames, leaky) or time (last trajectories are test)."),
    jitter: float = typer.Option(None, help="Light jitter strength (default 0.2): ColorJitter for the seed's networks, per-window brightness, contrast and gamma for tipnet; 0 turns it off."),
    normalize: bool = typer.Option(None, "--normalize/--no-normalize", help="The seed's networks: per-channel input normalisation with training-split statistics (the default)."),
    epochs: int = typer.Option(None, help="Maximum number of epochs (default 30)."),
    seed: int = typer.Option(None, help="Seed for the split, initialisation, batch order and augmentation (default 0)."),
    camera: str = typer.Option(None, help="Which camera's frames the seed's networks train on (default cam0)."),
    cameras: str = typer.Option(None, help="tipnet: the cameras to fuse, primary first (default cam0,cam1; cam0 alone for a one-camera rig)."),
    servo: bool = typer.Option(None, "--servo/--no-servo", help="tipnet: use the servo angle (default: when the dataset has a servo log); --no-servo trains the vision-only variant."),
    servo_history: bool = typer.Option(None, "--servo-history/--servo-angle", help="tipnet: read the servo angle's last 2 s (lags, changes, play operators, averages; the default) or the present angle alone."),
    temporal: str = typer.Option(None, help="tipnet: gru (the recent past, state carried frame to frame; the default) or none (each frame alone)."),
    orientation: bool = typer.Option(None, "--orientation/--no-orientation", help="tipnet: also estimate the tip's rotation (the default)."),
    input_norm: str = typer.Option(None, help="tipnet: dataset (standardise pixels with the training frames' statistics; the default) or image (each image with its own mean and spread, for rigs whose lighting changes between takes)."),
    vision_epochs: int = typer.Option(None, "--vision-epochs", help="tipnet: epochs of vision first, the image path fitted frame by frame before the windows and then kept fixed (default: as many as --epochs, at most 20; 0: off)."),
    image_path_init: str = typer.Option(None, "--image-path-init", help="tipnet: where the image path (trunk and camera-only head) starts: twin (the weights tipsense ships, pretrained on a twin corpus of many builds; the default), random, or a weights file written by `tipsense pretrain`; vision first then runs from it."),
    batch_size: int = typer.Option(None, help="Global batch size: frames for the seed's networks (default 32, split across ranks under torchrun), windows of 32 frames for tipnet (default 8)."),
    lr: float = typer.Option(None, help="Adam learning rate (default 1e-3 for the seed's networks, 3e-3 with cosine decay for tipnet)."),
    patience: int = typer.Option(None, help="Stop after this many epochs without a better validation figure (default 8)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its checkpoint with its own recipe (new --epochs/--patience; another option that contradicts the recipe is an error)."),
    device: str = typer.Option("auto", help="auto (CUDA when available), cpu, cuda or cuda:N."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as one JSON line."),
):
    """Train a tip-position network on a dataset (runs under torchrun for DDP)."""
    import sys

    from ..learn.train import train as run_train

    arch = {k: v for k, v in (("input_norm", input_norm), ("servo_history", servo_history)) if v is not None}
    s = run_train(dataset, out, model=model, resume=resume, device=device, progress=sys.stderr.isatty(),
                  split=split, jitter=jitter, normalize=normalize, epochs=epochs, seed=seed, camera=camera,
                  batch_size=batch_size, lr=lr, patience=patience, servo=servo, temporal=temporal,
                  orientation=orientation, vision_first_epochs=vision_epochs, arch=arch or None,
                  image_path_init=image_path_init,
                  cameras=None if cameras is None else [c.strip() for c in cameras.split(",") if c.strip()])
    import os

    if int(os.environ.get("RANK", 0)) == 0:
        best = next((h for h in s["history"] if h["epoch"] == s["best_epoch"]), None)
        summary = {k: v for k, v in s.items() if k != "history"}
        if best is not None:
            summary["best_val_mse_mm2"] = best["val_mse"]
        if json_out:
            print_json(summary)
        else:
            typer.echo(f"{out}: {s['epochs_run']} epochs, best epoch {s['best_epoch']}"
                       + (f", val MSE {best['val_mse']:.3f} mm² (mean over axes)" if best else "")
                       + (" (stopped early)" if s["stopped_early"] else ""))
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        # Under torchrun a gloo rank sometimes aborts in the interpreter's teardown, after all
        # its work ("terminate called without an active exception", no Python frame left; 1 run
        # in 80 here), and torchrun then fails the whole run. The run folder is complete and the
        # process group destroyed, so leave without the teardown.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


@app.command()
@user_errors
def pretrain(
    dataset: Path = typer.Argument(..., help="Dataset folder written by `tipsense prepare` (a twin corpus of many builds, say): every take trains."),
    out: Path = typer.Option(..., "--out", help="Weights file to write (safetensors), for `tipsense train --image-path-init`."),
    epochs: int = typer.Option(6, min=1, help="Epochs over every labelled frame."),
    seed: int = typer.Option(0, help="Seed for the initialisation, frame order and light jitter."),
    cameras: str = typer.Option("cam0,cam1", help="The cameras, primary first, as the runs that start from it will fuse them."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as one JSON line."),
):
    """Pretrain TipNet's image path frame by frame on a dataset, for runs to start from."""
    import sys

    from ..learn.pretrain import pretrain_image_path
    from ..learn.recipe import TipNetRecipe

    names = tuple(c.strip() for c in cameras.split(",") if c.strip())
    s = pretrain_image_path(dataset, out, epochs=epochs, seed=seed, recipe=TipNetRecipe(cameras=names),
                            progress=sys.stderr.isatty())
    if json_out:
        print_json(s)
    else:
        typer.echo(f"{out}: the image path fitted to {s['frames']} frames of {s['takes']} takes, "
                   f"train MSE {s['train_mse'][-1]:.4f} (standardised) after {epochs} epochs")


@app.command()
@user_errors
def evaluate(
    run: Path = typer.Argument(..., help="Run folder written by `tipsense train`."),
    data: Path = typer.Option(None, "--data", help="Dataset folder (default: the one the run was trained on)."),
    split: str = typer.Option("test", help="Part of the run's split: test, val, train, or all (every frame of --data)."),
    report: bool = typer.Option(True, "--report/--no-report", help="Write report.md and plots/ into the run."),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as one JSON object (last line)."),
):
    """Per-axis MSE/RMSE and Euclidean error of a run on its test split, with a report."""
    from ..report.report import evaluate_and_report

    r = evaluate_and_report(run, data, split=split, report=report)
    if json_out:
        print_json(r)
        return
    from ..report.report import metrics_table, uncertainty_section

    typer.echo(metrics_table(r))
    for line in uncertainty_section(r):  # a model that reports sigma and validity flags
        typer.echo(line)
    if report:
        typer.echo(f"report: {run / 'report.md'}")


@app.command()
@user_errors
def baseline(
    dataset: Path = typer.Argument(..., help="Dataset folder written by `tipsense prepare`."),
    method: str = typer.Option("werner", help="mean, servo (servo angle alone), servo-history (the servo angle's last 2 s "
                               "through gradient-boosted trees, no image) or werner (3x3 grid features + RBF SVR)."),
    split: str = typer.Option("trajectory", help="Split kind, made as `train` makes it with --seed."),
    seed: int = typer.Option(0, help="Split seed."),
    camera: str = typer.Option("cam0", help="Camera whose frames to use."),
    run: Path = typer.Option(None, "--run", help="Use this run folder's split.json (the takes a trained model was judged on) instead of --split/--seed."),
    json_out: bool = typer.Option(False, "--json", help="Print the metrics as one JSON object (last line)."),
):
    """A non-network baseline on the same split and metrics as `evaluate`."""
    from ..learn.baselines import evaluate_baseline

    if run is not None:
        from ..data.dataset import read_split

        split = read_split(run / "split.json")
    r = evaluate_baseline(method, dataset, split=split, seed=seed, camera=camera)
    if json_out:
        print_json(r)
        return
    from ..report.report import condition_table, metrics_table

    typer.echo(metrics_table(r))
    if r.get("by_condition"):
        typer.echo("\n" + condition_table(r))


@app.command()
@user_errors
def reproduce(
    out: Path = typer.Option(..., "--out", help="Folder for the studies, datasets, runs and the table (must not exist)."),
    quick: bool = typer.Option(False, "--quick", help="Small studies and few epochs: under 15 minutes on 2 CPU cores."),
):
    """The seed's experiments on the simulator, as one markdown table."""
    from ..pipelines.reproduce import reproduce as run_reproduce

    table = run_reproduce(out, quick=quick)
    typer.echo(table.read_text())
    typer.echo(f"table: {table}")
