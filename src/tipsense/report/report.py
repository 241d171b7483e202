"""``report.md`` and ``plots/`` for an evaluated run: the error table per test trajectory and
overall (and per recording condition when the data names them), predicted against true x, y, z
over time (with the 95 % band of a model that reports sigma), the error histogram and error against
bend; for such a model also the reliability plot and the validity flags' table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import norm

from ..fsutil import atomic_dir, write_text_atomic
from ..learn.evaluate import predict_dataset
from ..learn.metrics import prediction_metrics
from ..models import read_model_meta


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
    # matplotlib on demand, its Agg backend chosen before pyplot loads: no display where reports are written
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    for tid, g in pred.groupby("trajectory", sort=True):
        fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
        for ax, a in zip(axes, "xyz"):
            ax.plot(g["t"], g[a], label="true", lw=1.2)
            ax.plot(g["t"], g[f"p{a}"], label="predicted", lw=1.0)
            if f"s{a}" in g:
                half = 1.96 * g[f"s{a}"]
                ax.fill_between(g["t"], g[f"p{a}"] - half, g[f"p{a}"] + half, color="C1", alpha=0.2, lw=0,
                                label="95 % band")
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
    names += ["error_histogram.png", "error_vs_bend.png"]
    if all(f"s{a}" in pred for a in "xyz"):
        _reliability_plot(folder / "reliability.png", pred)
        names.append("reliability.png")
    return names


def reliability_curve(pred: pd.DataFrame, levels: np.ndarray) -> np.ndarray:
    """Observed share of (frame, axis) pairs inside the central interval of each nominal level."""
    err = np.abs(pred[["px", "py", "pz"]].to_numpy() - pred[["x", "y", "z"]].to_numpy())
    z = (err / pred[["sx", "sy", "sz"]].to_numpy()).ravel()
    return np.array([(z <= norm.ppf(0.5 + p / 2)).mean() for p in levels])


def _reliability_plot(path: Path, pred: pd.DataFrame) -> None:
    import matplotlib.pyplot as plt

    levels = np.linspace(0.05, 0.99, 40)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--", label="calibrated")
    ax.plot(levels, reliability_curve(pred, levels), label="all frames")
    if "flagged" in pred and (~pred["flagged"]).any() and pred["flagged"].any():
        ax.plot(levels, reliability_curve(pred[~pred["flagged"]], levels), label="frames flagged valid")
    ax.set_xlabel("nominal interval (share)")
    ax.set_ylabel("observed share inside")
    ax.set_title("reliability of sigma (x, y, z)")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def uncertainty_section(result: dict[str, Any]) -> list[str]:
    """Coverage of the sigmas and the validity flags, as markdown lines (none for a model without)."""
    if "coverage" not in result:
        return []
    u, cov = result["uncertainty"], result["coverage"]
    lines = ["## Uncertainty and validity", "",
             "| frames | 68 % interval holds | 95 % interval holds | mean sigma x / y / z mm | eucl. mean mm |",
             "|---|---|---|---|---|",
             f"| all labelled ({result['n_frames']}) | {cov['68']:.3f} | {cov['95']:.3f} | "
             + " / ".join(f"{u['mean_sigma_mm'][a]:.2f}" for a in "xyz") + f" | {result['euclid_mm']['mean']:.2f} |"]
    if u.get("unflagged"):
        cu = u["coverage_unflagged"]
        lines.append(f"| flagged valid ({u['unflagged']['n_frames']}) | {cu['68']:.3f} | {cu['95']:.3f} | | "
                     f"{u['unflagged']['euclid_mm']['mean']:.2f} |")
    if u.get("orientation_coverage"):
        oc = u["orientation_coverage"]
        lines += ["", f"Orientation (rotation-vector axes): 68 % interval holds {oc['68']:.3f}, 95 % {oc['95']:.3f}."]
    v = result.get("validity")
    if v:
        share = lambda x: "n/a" if x is None else f"{100 * x:.1f} %"  # noqa: E731
        reasons = ", ".join(f"{k} {n}" for k, n in v["by_reason"].items()) or "none"
        lines += ["", f"Validity over all {v['frames']} frames of the part (the sync flash included): {v['flagged']} "
                      f"flagged ({reasons}); {share(v['flash_flagged'])} of the {v['flash_frames']} flash frames, "
                      f"{share(v['labelled_flagged'])} of the {v['labelled_frames']} frames with a valid label."]
    return lines + [""]


def write_report(run: str | Path, pred: pd.DataFrame, result: dict[str, Any], meta: dict[str, Any]) -> Path:
    run = Path(run)
    with atomic_dir(run / "plots", overwrite=True) as tmp:
        names = _plots(tmp, pred)
    cfg = meta.get("recipe", meta.get("config", {}))  # "config": runs trained before the recipe
    text = [
        f"# Evaluation of `{run.name}`",
        "",
        f"Model `{meta['architecture']}`, input {meta['input']['width']}x{meta['input']['height']} "
        f"({meta['input'].get('camera', 'cam0')}), split `{cfg.get('split', '?')}` part `{result['split']}`, "
        f"{result['n_frames']} frames.",
        "",
        f"Training command: `{meta.get('command', '?')}`",
        "",
        f"Recipe: `{json.dumps(cfg)}`",
        "",
        metrics_table(result),
        "",
    ]
    if result.get("by_condition"):
        text += ["## By recording condition", "", condition_table(result), ""]
    text += uncertainty_section(result)
    text += [
        "## Plots",
        "",
    ]
    text += [f"![{n}](plots/{n})" for n in names]
    path = run / "report.md"
    write_text_atomic(path, "\n".join(text) + "\n")
    return path


def evaluate_and_report(run: str | Path, data: str | Path | None = None, *, split: str = "test",
                        report: bool = True) -> dict[str, Any]:
    """``tipsense evaluate``: the figures of tipsense.learn.evaluate.evaluate_run, and with
    ``report`` the run's report.md and plots/ written from the same predictions."""
    run = Path(run)
    pred = predict_dataset(run, data, split=split)
    result = prediction_metrics(pred, split=split)
    if report:
        write_report(run, pred, result, read_model_meta(run))
    return result
