"""Verbs of the digital twin: simulate, preview."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, parse_size, user_errors


@app.command()
@user_errors
def simulate(
    out: Path = typer.Option(..., "--out", help="Study folder to create (one raw session per trajectory)."),
    trajectories: int = typer.Option(6, "--trajectories", min=1, help="Number of sessions (takes) to record."),
    seconds: float = typer.Option(20.0, "--seconds", min=2.0, help="Length of each take after the sync flash, s."),
    marker: bool = typer.Option(True, "--marker/--no-marker", help="White circular marker on the base."),
    seed: int = typer.Option(0, "--seed", help="Random seed: the same seed writes the same bytes."),
    size: str = typer.Option("480x360", "--size", help="Camera resolution WIDTHxHEIGHT."),
    conditions: str = typer.Option(
        "free,contact,payload,push", "--conditions",
        help="Load scenarios mixed over the takes (take i gets the i-th, cycling): free, contact "
             "(an object in the finger's path), payload (a mass at the tip), push (brief tip forces). "
             "'free' alone gives a study with no loads."),
    ambient: float = typer.Option(
        None, "--ambient",
        help="Room light leaking into every take (0 dark .. 1 daylight; default studies draw 0..1.2 per take). "
             "A value such as 4 records a room brighter than any default study."),
    wear: float = typer.Option(
        None, "--wear", help="Wear of every take's finger, 0 new .. 1 worn out (default: grows over each build's takes)."),
    workers: int = typer.Option(
        0, "--workers", min=0, help="Takes recorded at once, each in its own process (0: one per CPU core). "
                                    "The bytes written do not depend on it."),
):
    """Record a simulated study with the digital twin of the rig."""
    from ..sim.loads import parse_conditions
    from ..sim.study import simulate_study

    look = {k: v for k, v in (("ambient", ambient), ("wear", wear)) if v is not None}
    sessions = simulate_study(
        out, trajectories=trajectories, seconds=seconds, marker=marker, seed=seed, size=parse_size(size),
        conditions=parse_conditions(conditions), look=look or None, workers=workers or None,
    )
    typer.echo(f"wrote {len(sessions)} sessions to {out}")


@app.command()
@user_errors
def preview(
    out: Path = typer.Option(..., "--out", help="PNG file to write."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    size: str = typer.Option("480x360", "--size", help="Camera resolution WIDTHxHEIGHT."),
):
    """Draw a grid of simulated frames across bend, lighting, wear and marker."""
    from ..sim.preview import write_preview

    write_preview(out, seed=seed, size=parse_size(size))
    typer.echo(f"wrote {out}")
