"""Verb that turns raw sessions into a dataset: prepare."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import app, parse_size, print_json, user_errors  # noqa: F401


@app.command()
@user_errors
def prepare(
    sessions: list[Path] = typer.Argument(..., help="Raw session folders (or study folders holding them)."),
    out: Path = typer.Option(..., "--out", help="Dataset folder to create; must not exist."),
    tip: str = typer.Option("tip", help="Motive rigid body of the fingertip (default: session.json's, else 'tip')."),
    base: str = typer.Option("base", help="Motive rigid body of the finger base (default: session.json's, else 'base')."),
    offset: float = typer.Option(None, help="Clock offset in seconds, t_host = t_mocap + offset; skips flash sync."),
    units: str = typer.Option(None, "--units", help="Length unit of the Motive exports (mm, cm or m), for exports without a Length Units row; beats session.json's mocap.units; must agree with the file's row when it has one."),
    min_sync_confidence: float = typer.Option(
        0.5, "--min-sync-confidence", min=0.0, max=0.99,
        help="How clearly the sync flash must stand out in each stream (0..1; 0.5: twice as strong as any "
        "other candidate). Lower it on purpose to accept a weaker flash; the value is recorded in meta/info.json.",
    ),
    size: str = typer.Option("224x224", help="Image cache size WIDTHxHEIGHT (the training input size)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as one JSON line."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
):
    """Turn raw sessions into a dataset: flash sync, mocap cleaning, labels, image cache."""
    from ..prepare.build import prepare_dataset

    summary = prepare_dataset(sessions, out, tip=tip, base=base, offset=offset, size=parse_size(size), progress=progress, units=units,
                               min_sync_confidence=min_sync_confidence)
    f = summary["frames"]
    inv = ", ".join(f"{k} {v}" for k, v in f["invalid"].items())
    typer.echo(f"{out}: {f['total']} frames, {f['valid']} valid, dropped: {inv}")
    for sid, s in summary["sessions"].items():
        err = s.get("truth_error_ms")
        vs_truth = "" if err is None else f", {err:+.1f} ms vs the simulator's truth"
        typer.echo(f"  {sid}: offset {s['mocap_to_host_s']:+.4f} s ({s['method']}, confidence {s['confidence']:.2f}{vs_truth}), "
                   f"{s['frames']['valid']}/{s['frames']['total']} frames valid" + (f", {len(s['warnings'])} warning(s)" if s.get("warnings") else ""))
    if json_out:
        print_json(summary)
