"""The accuracy benchmark's report: a markdown file of its tables and a bar plot of each model's
Euclidean MSE per study, both written atomically under the output folder."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tipsense.fsutil import atomic_file, write_text_atomic  # noqa: E402

LABELS = {"default": "default", "default-scratch": "default, image path from random", "simplecnn": "SimpleCNN (seed recipe)", "servo-history": "`servo-history`",
          "mean": "`mean`"}


def _num(v, fmt: str = ".1f", dash: str = "–") -> str:
    return dash if v is None else format(v, fmt)


def _coverage(m: dict) -> str:
    """Position coverage, and the orientation's after a semicolon when the model gives one."""
    c, o = m.get("coverage"), m.get("orientation_coverage")
    if not c:
        return "–"
    text = f"{100 * c['68']:.0f} / {100 * c['95']:.0f} %"
    return text + (f"; orientation {100 * o['68']:.0f} / {100 * o['95']:.0f} %" if o else "")


def _under_reach(m: dict) -> str:
    u = m.get("under_reach")
    if not u or u["mean_signed_x_mm"] is None:
        return "–"
    return f"{u['mean_signed_x_mm']:+.1f} mm ({u['frames']} fr)"


def study_table(name: str, r: dict) -> list[str]:
    t = r["takes"]
    lines = [f"### {name}: seed {r['seed']}, {r['conditions']}, marker {'on' if r['marker'] else 'off'}; "
             f"takes {t['train']} / {t['val']} / {t['test']} (test: {', '.join(r['test_takes'])})", "",
             "| model | Euclidean MSE mm² | MSE x | MSE y | MSE z | mean error mm | orientation ° | "
             "under-reach >45° | coverage 68 / 95 |", "|---|---|---|---|---|---|---|---|---|"]
    for model, m in r["models"].items():
        mse = m["mse_mm2"]
        lines.append(f"| {LABELS.get(model, model)} | {m['mse_sum_mm2']:.1f} | {mse['x']:.1f} | {mse['y']:.1f} | "
                     f"{mse['z']:.2f} | {m['euclid_mm']['mean']:.2f} | {_num(m['orientation_deg'], '.2f')} | "
                     f"{_under_reach(m)} | {_coverage(m)} |")
    conditions = sorted({c for m in r["models"].values() for c in m["by_condition"]})
    if conditions:
        lines += ["", "Euclidean MSE by condition, mm² (test frames):", "",
                  "| model | " + " | ".join(conditions) + " |", "|---" * (len(conditions) + 1) + "|"]
        for model, m in r["models"].items():
            cells = [_num((m["by_condition"].get(c) or {}).get("mse_sum_mm2")) for c in conditions]
            lines.append(f"| {LABELS.get(model, model)} | " + " | ".join(cells) + " |")
    takes = r["test_takes"]
    lines += ["", "Euclidean MSE by test take, mm²:", "", "| model | " + " | ".join(takes) + " |",
              "|---" * (len(takes) + 1) + "|"]
    for model, m in r["models"].items():
        lines.append(f"| {LABELS.get(model, model)} | " + " | ".join(_num(m["by_take"].get(t)) for t in takes) + " |")
    return lines + [""]


def ratio_table(summary: dict) -> list[str]:
    keys = list(summary["geomean"])  # default/<model>
    lines = ["| study | " + " | ".join(f"default ÷ {LABELS.get(k.split('/', 1)[1])}" for k in keys) + " |",
             "|---" * (len(keys) + 1) + "|"]
    for name, r in summary["studies"].items():
        lines.append(f"| {name} | " + " | ".join(f"{_num(r['ratios'].get(k), '.2f')}x" for k in keys) + " |")
    g = summary["geomean"]
    lines.append("| **geometric mean** | " + " | ".join(f"**{_num(g[k], '.2f')}x**" for k in keys) + " |")
    return lines


def timing_lines(summary: dict) -> list[str]:
    runs = [m for m in LABELS if any(f"run-{m}" in r["step_seconds"] for r in summary["studies"].values())]
    heads = ["simulate", "prepare", *(f"train {LABELS[m]}" for m in runs), "rest"]
    lines = ["| study | " + " | ".join(heads) + " | total s |", "|---" * (len(heads) + 2) + "|"]
    for name, r in summary["studies"].items():
        s = {k: (v or 0.0) for k, v in r["step_seconds"].items()}
        main = [s.get("study", 0), s.get("dataset", 0), *(s.get(f"run-{m}", 0) for m in runs)]
        rest = sum(s.values()) - sum(main)
        lines.append(f"| {name} | " + " | ".join(f"{v:.0f}" for v in [*main, rest]) + f" | {sum(s.values()):.0f} |")
    return lines


def plot(summary: dict, path: Path) -> Path:
    """Bars: each model's Euclidean MSE over the `mean` baseline's on the same study (so studies of
    different difficulty share one linear axis), labelled with the MSE in mm²."""
    studies = list(summary["studies"])
    models = [m for m in next(iter(summary["studies"].values()))["models"] if m != "mean"]
    width = 0.8 / len(models)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.5 * len(studies) + 2), 4.2))
    for k, model in enumerate(models):
        xs = [i + (k - (len(models) - 1) / 2) * width for i in range(len(studies))]
        mse = [summary["studies"][s]["models"][model]["mse_sum_mm2"] for s in studies]
        share = [v / summary["studies"][s]["models"]["mean"]["mse_sum_mm2"] for v, s in zip(mse, studies)]
        bars = ax.bar(xs, share, width, label=LABELS.get(model, model).strip("`"))
        ax.bar_label(bars, [f"{v:.0f}" if v >= 10 else f"{v:.1f}" for v in mse], fontsize=7, padding=1)
    ax.axhline(1.0, color="0.3", lw=1, ls="--", label="mean baseline")
    ax.set_xticks(range(len(studies)), studies)
    ax.set_ylabel("Euclidean MSE ÷ the mean baseline's\n(bar labels: mm²)")
    ax.set_title(f"tipsense accuracy benchmark on unseen takes ({summary['size']['name']}: "
                 f"{summary['size']['takes']} takes x {summary['size']['seconds']:g} s)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def write_report(out: Path, summary: dict) -> tuple[Path, Path]:
    """``out/accuracy.md`` and ``out/accuracy.png``."""
    png = plot(summary, out / "accuracy.png")
    size = summary["size"]
    lines = [f"# Accuracy benchmark ({size['name']}: {size['takes']} takes x {size['seconds']:g} s at {size['camera']} "
             "per study, trajectory split)", "",
             "Euclidean MSE is the sum of the per-axis MSEs over the unseen test takes. Under-reach: the mean "
             "signed x error (positive beyond the truth, toward the bend) on test frames bent more than 45°. "
             "Coverage: the share of (frame, axis) errors within the model's 1 and 1.96 sigma.", "",
             "![Euclidean MSE per study](accuracy.png)", "", "## Ratios", "", *ratio_table(summary), "",
             "## Per study", ""]
    for name, r in summary["studies"].items():
        lines += study_table(name, r)
    if (out / "learning_curve.png").is_file():  # benchmarks/learning_curve.py wrote its plot beside this report
        lines += ["## Learning curve (benchmarks/learning_curve.py)", "", "![learning curve](learning_curve.png)", ""]
    lines += ["## Wall time of each step, s (as recorded when the step ran)", "", *timing_lines(summary), ""]
    md = out / "accuracy.md"
    write_text_atomic(md, "\n".join(lines))
    return md, png
