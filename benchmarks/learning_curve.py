"""How many takes must a lab record? Test MSE of the default estimator and of SimpleCNN (the seed's
recipe) against the number of training takes (default 4, 8, 16, 32), on one mixed twin study
whose test takes are held fixed (issue 27's learning curve).

    python benchmarks/learning_curve.py --work DIR --out DIR [--counts 4,8,16,32] [--test-takes 8]
                                        [--seed 0] [--quick] [--docs-plot docs/learning_curve.png]
                                        [--seconds S --size WxH]

One study is simulated (the CLI, resumable steps under --work): its last --test-takes takes are
prepared once as the test dataset; for each count N the first takes of the rest, as many as
tipsense's trajectory split needs to train on N (with its validation takes for early stopping),
are prepared, both networks trained on them with the accuracy benchmark's recipes, and each run
evaluated on all frames of the test dataset (`evaluate RUN --data TEST --split all`). Beside them,
the `mean` baseline of the same training takes (their mean label) on the same test frames.
Writes learning_curve.md and learning_curve.png under --out (and the PNG to --docs-plot: by
default docs/learning_curve.png at the full size, nowhere with --quick); one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from accuracy import FULL, QUICK, train_args  # noqa: E402
from accuracy_report import LABELS  # noqa: E402
from cli_steps import BENCHMARKS, StepFailed, Steps, takes_for_training  # noqa: E402
from tipsense.fsutil import atomic_file, write_text_atomic  # noqa: E402

CONDITIONS = "free,contact,payload,push"
CURVE_NETWORKS = ("default", "simplecnn")  # accuracy.py's networks but default-scratch


def study_sessions(study: Path) -> list[Path]:
    """The study's session folders in recording order (study.json's list)."""
    meta = json.loads((study / "study.json").read_text())
    return [study / s["name"] for s in meta["sessions"]]


def mean_baseline_mse(train_data: Path, split: dict, test_data: Path) -> float:
    """Euclidean MSE on the test dataset's labelled cam0 frames of predicting the training takes'
    mean position (cam0's labelled frames of the run's training part)."""
    train = pd.read_parquet(train_data / "frames.parquet", columns=["trajectory", "camera", "valid", "x", "y", "z"])
    train = train[train["trajectory"].isin(split["train"]) & (train["camera"] == "cam0") & train["valid"]]
    test = pd.read_parquet(test_data / "frames.parquet", columns=["camera", "valid", "x", "y", "z"])
    test = test[(test["camera"] == "cam0") & test["valid"]]
    mean = train[["x", "y", "z"]].to_numpy(float).mean(axis=0)
    return float(((test[["x", "y", "z"]].to_numpy(float) - mean) ** 2).mean(axis=0).sum())


def plot(points: list[dict], path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    takes = [p["train_takes"] for p in points]
    for model in (*CURVE_NETWORKS, "mean"):
        ax.plot(takes, [p["mse_sum_mm2"][model] for p in points], "o-" if model != "mean" else "--",
                label=LABELS.get(model, model).strip("`") + (" baseline" if model == "mean" else ""))
    ax.set_xscale("log", base=2)
    ax.set_xticks(takes, [str(t) for t in takes])
    ax.set_yscale("log")
    ax.set_xlabel("training takes")
    ax.set_ylabel("Euclidean MSE on the fixed test takes, mm²")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the study, datasets and runs (kept; reruns resume)")
    ap.add_argument("--out", type=Path, required=True, help="folder for learning_curve.md and learning_curve.png")
    ap.add_argument("--counts", default=None, help="training takes per point (default 4,8,16,32; --quick 3,4)")
    ap.add_argument("--test-takes", type=int, default=None, help="takes held out as the test set (default 8; --quick 2)")
    ap.add_argument("--seed", type=int, default=0, help="the study's seed, also the splits' and the trainings'")
    ap.add_argument("--quick", action="store_true", help="short small takes and a couple of epochs: checks the chain")
    ap.add_argument("--docs-plot", type=Path, default=None,
                    help="also write the plot here (default docs/learning_curve.png at the full size; none with --quick)")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per take (overrides the size's)")
    ap.add_argument("--size", default=None, help="camera resolution WxH (overrides the size's)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of each training and evaluation")
    a = ap.parse_args(argv)
    size = QUICK if a.quick else FULL
    overrides = {k: v for k, v in (("seconds", a.seconds), ("size", a.size)) if v is not None}
    if overrides:
        size = replace(size, name=size.name + "-" + "-".join(f"{k}{v}" for k, v in overrides.items()), **overrides)
    try:
        counts = sorted({int(c) for c in (a.counts or ("3,4" if a.quick else "4,8,16,32")).split(",") if c.strip()})
    except ValueError:
        ap.error(f"--counts must be comma-separated whole numbers, got {a.counts!r}")
    if not counts or counts[0] < 1:
        ap.error("--counts needs at least one count of 1 or more")
    n_test = a.test_takes or (2 if a.quick else 8)
    pool = takes_for_training(counts[-1])
    docs_plot = a.docs_plot if a.docs_plot is not None or a.quick else BENCHMARKS.parent / "docs" / "learning_curve.png"
    work = a.work.resolve() / f"learning-curve-{size.name}-seed{a.seed}-{pool}+{n_test}"
    out = a.out.resolve()
    steps = Steps(threads=a.threads)
    t0 = time.perf_counter()
    points = []
    try:
        steps.say(f"study: {pool + n_test} takes x {size.seconds:g} s at {size.size} ({pool} to train from, {n_test} to test)")
        study = steps.folder(work / "study", steps.cli(
            "simulate", "--out", work / "study", "--trajectories", pool + n_test, "--seconds", size.seconds,
            "--seed", a.seed, "--size", size.size, "--conditions", CONDITIONS), "simulate")
        sessions = study_sessions(study)
        test = steps.folder(work / "test-dataset", steps.cli("prepare", *sessions[-n_test:], "--out", work / "test-dataset",
                                                             "--no-progress"), "prepare the test takes", after=(study,))
        for n in counts:
            steps.say(f"[{len(points) + 1}/{len(counts)}] {n} training takes")
            m = takes_for_training(n)
            data = steps.folder(work / f"dataset-{n}", steps.cli("prepare", *sessions[:m], "--out", work / f"dataset-{n}",
                                                                 "--no-progress"), f"prepare {m} takes", after=(study,))
            point = {"train_takes": n, "dataset_takes": m, "mse_sum_mm2": {}, "mse_mm2": {}}
            for model in CURVE_NETWORKS:
                run = steps.folder(work / f"run-{n}-{model}", steps.cli(
                    "train", data, "--out", work / f"run-{n}-{model}", *train_args(model, size, a.seed)), f"train {model}",
                    after=(data,))
                split = json.loads((run / "split.json").read_text())
                if len(split["train"]) != n:  # the split rule changed under us: the point would be mislabelled
                    raise StepFailed(f"{run / 'split.json'}: {len(split['train'])} training takes, expected {n}")
                r = steps.json(work / f"evaluate-{n}-{model}.json", steps.cli(
                    "evaluate", run, "--data", test, "--split", "all", "--json", "--no-report"), f"evaluate {model}",
                    after=(run, test))
                point["mse_sum_mm2"][model], point["mse_mm2"][model] = r["mse_sum_mm2"], r["mse_mm2"]
            point["mse_sum_mm2"]["mean"] = mean_baseline_mse(data, split, test)
            points.append(point)
    except StepFailed as e:
        print(f"learning_curve: {e}", file=sys.stderr)
        return 1
    title = (f"Learning curve: one mixed twin study (seed {a.seed}, {size.seconds:g} s takes at {size.size}), "
             f"{n_test} fixed test takes")
    plot_title = title.replace(" (", "\n(", 1)
    png = out / "learning_curve.png"
    plot(points, png, plot_title)
    if docs_plot is not None:
        docs_plot.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(docs_plot) as tmp:
            shutil.copyfile(png, tmp)
    lines = [f"# {title}", "", "Euclidean MSE on every labelled frame of the test takes, mm² "
             "(`mean`: the training takes' mean position).", "", "![learning curve](learning_curve.png)", "",
             "| training takes (of a dataset of) | default | SimpleCNN | `mean` |", "|---|---|---|---|"]
    for p in points:
        s = p["mse_sum_mm2"]
        lines.append(f"| {p['train_takes']} ({p['dataset_takes']}) | {s['default']:.1f} | {s['simplecnn']:.1f} | {s['mean']:.1f} |")
    write_text_atomic(out / "learning_curve.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(json.dumps({"benchmark": "learning_curve", "size": size.name, "seed": a.seed, "test_takes": n_test,
                      "seconds_per_take": size.seconds, "camera": size.size, "points": points,
                      "seconds": time.perf_counter() - t0, "plot": str(png),
                      "docs_plot": None if docs_plot is None else str(docs_plot.resolve())}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
