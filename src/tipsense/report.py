"""``report.md`` and ``plots/`` for an evaluated run: the error table per test trajectory and
overall (and per recording condition when the data names them), predicted against true x, y, z
over time, the error histogram and error against bend."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .fsutil import atomic_dir, write_text_atomic


def _row(name: str, m: dict[str, Any]) -> str:
    mse, rmse, e = m["mse_mm2"], m["rmse_mm"], m["euclid_mm"]
    return (f"| {name} | {m['n_frames']} | {mse['x']:.3f} | {mse['y']:.3f} | {mse['z']:.3f} | "
            f"{rmse['x']:.2f} | {rmse['y']:.2f} | {rmse['z']:.2f} | {e['mean']:.2f} | {e['median']:.2f} | {e['p95']:.2f} |")


def metrics_table(result: dict[str, Any]) -> str:
    head = ("| trajectory | frames | MSE x mm² | MSE y mm² | MSE z mm² | RMSE x mm | RMSE y mm | RMSE z mm "
            "| eucl. mean mm | eucl. median mm | eucl. p95 mm |\n|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head] + [_row(t, m) for t, m in result.get("per_trajectory", {}).items()]
    lines.append(_row("**all**", result))
    return "\n".join(lines)


def condition_table(result: dict[str, Any]) -> str:
    """The error table per recording condition (free, contact, ...); empty without ``by_condition``."""
    by_condition = result.get("by_condition")
    if not by_condition:
        return ""
    head = ("| condition | frames | MSE x mm² | MSE y mm² | MSE z mm² | RMSE x mm | RMSE y mm | RMSE z mm "
            "| eucl. mean mm | eucl. median mm | eucl. p95 mm |\n|---|---|---|---|---|---|---|---|---|---|---|")
    return "\n".join([head] + [_row(c, m) for c, m in by_condition.items()])


def _plots(folder: Path, pred: pd.DataFrame) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    for tid, g in pred.groupby("trajectory", sort=True):
        fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
        for ax, a in zip(axes, "xyz"):
            ax.plot(g["t"], g[a], label="true", lw=1.2)
            ax.plot(g["t"], g[f"p{a}"], label="predicted", lw=1.0)
            ax.set_ylabel(f"{a} (mm)")
        axes[0].legend(loc="upper right")
        axes[0].set_title(f"trajectory {tid}")
        axes[-1].set_xlabel("t (s)")
        fig.tight_layout()
        name = f"trajectory_{tid}.png"
        fig.savefig(folder / name, dpi=80)
        plt.close(fig)
        names.append(name)
    err = np.linalg.norm(pred[["px", "py", "pz"]].to_numpy() - pred[["x", "y", "z"]].to_numpy(), axis=1)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(err, bins=40)
    ax.set_xlabel("Euclidean error (mm)")
    ax.set_ylabel("frames")
    fig.tight_layout()
    fig.savefig(folder / "error_histogram.png", dpi=80)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter(pred["bend_deg"], err, s=4, alpha=0.5)
    ax.set_xlabel("bend (deg)")
    ax.set_ylabel("Euclidean error (mm)")
    fig.tight_layout()
    fig.savefig(folder / "error_vs_bend.png", dpi=80)
    plt.close(fig)
    return names + ["error_histogram.png", "error_vs_bend.png"]


def write_report(run: str | Path, pred: pd.DataFrame, result: dict[str, Any], meta: dict[str, Any]) -> Path:
    run = Path(run)
    with atomic_dir(run / "plots", overwrite=True) as tmp:
        names = _plots(tmp, pred)
    cfg = meta.get("config", {})
    text = [
        f"# Evaluation of `{run.name}`",
        "",
        f"Model `{meta['architecture']}`, input {meta['input']['width']}x{meta['input']['height']} "
        f"({meta['input'].get('camera', 'cam0')}), split `{cfg.get('split', '?')}` part `{result['split']}`, "
        f"{result['n_frames']} frames.",
        "",
        f"Training command: `{meta.get('command', '?')}`",
        "",
        f"Config: `{json.dumps(cfg)}`",
        "",
        metrics_table(result),
        "",
    ]
    if result.get("by_condition"):
        text += ["## By recording condition", "", condition_table(result), ""]
    text += [
        "## Plots",
        "",
    ]
    text += [f"![{n}](plots/{n})" for n in names]
    path = run / "report.md"
    write_text_atomic(path, "\n".join(text) + "\n")
    return path
