"""TipNet's input resolution on the accuracy benchmark's studies: each study's takes prepared again
with TipNet's luma cache reduced by another box factor (3: 160x120 from 480x360, where the default
reads 120x90), the default recipe trained on it with the benchmark's settings (at most 20 epochs,
patience 6, the study's seed as the split's and the initialisation's), and judged on the same
unseen takes beside the benchmark's own default and SimpleCNN runs.

    python benchmarks/luma_resolution.py --work W [--studies mixed-1,mixed-2] [--factor 3] [--quick]

W is benchmarks/accuracy.py's --work after it ran those studies (it reads W/<size>/<study>/study and
the evaluate-*.json files there; its default's figure is shown where its run-default was trained
with today's recipe). Writes W/<size>/<study>/dataset-luma<F>/, run-default-luma<F>/
and evaluate-default-luma<F>.json, each skipped when present, so an interrupted run resumes. The
factor is an experiment's knob (tipsense.prepare.build.prepare_dataset's luma_factor), not a CLI
option. Prints one line per study and one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from accuracy import FULL, QUICK, STUDIES
from tipnet_training_variants import variant_recipe

from tipsense.fsutil import write_text_atomic
from tipsense.learn.evaluate import evaluate_run
from tipsense.learn.train import train
from tipsense.prepare.build import prepare_dataset


def study_row(root: Path, seed: int, factor: int, epochs: int, patience: int) -> dict:
    """Prepare, train and evaluate one study at ``factor`` (each step skipped when done)."""
    data, run = root / f"dataset-luma{factor}", root / f"run-default-luma{factor}"
    scored = root / f"evaluate-default-luma{factor}.json"
    t0 = time.perf_counter()
    if not data.exists():
        prepare_dataset([root / "study"], data, progress=False, luma_factor=factor)
    if not run.exists():
        train(data, run, model="tipnet", recipe=recipe_for(seed, epochs, patience), progress=False)
    if not scored.exists():
        write_text_atomic(scored, json.dumps(evaluate_run(run)))
    mine = json.loads(scored.read_text())
    row = {"mse_sum_mm2": mine["mse_sum_mm2"], "mse_mm2": mine["mse_mm2"], "coverage": mine.get("coverage"),
           "by_take": {t: m["mse_sum_mm2"] for t, m in mine.get("per_trajectory", {}).items()},
           "seconds": round(time.perf_counter() - t0, 1)}
    return row | benchmark_figures(root, run)


def benchmark_figures(root: Path, run: Path) -> dict:
    """The benchmark's own runs on the same split: SimpleCNN's MSE, and as the default's that of its
    run with ``run``'s recipe (`default` or `default-scratch`, by where the image path started; a
    study run before the default last changed holds a former default's run); None where there is none."""
    def recipe(path: Path) -> dict:
        return json.loads(path.read_text())["recipe"]

    def mse(model: str) -> float | None:
        path = root / f"evaluate-{model}.json"
        return json.loads(path.read_text())["result"]["mse_sum_mm2"] if path.exists() else None

    mine_recipe = recipe(run / "model.json")
    same = [m for m in ("default", "default-scratch")
            if (root / f"run-{m}" / "model.json").exists() and recipe(root / f"run-{m}" / "model.json") == mine_recipe]
    return {"default_mse_sum_mm2": mse(same[0]) if same else None, "simplecnn_mse_sum_mm2": mse("simplecnn")}


def recipe_for(seed: int, epochs: int, patience: int):
    """The default recipe from a random image path (the shipped one is pretrained at the default's
    luma size), as the accuracy benchmark trains `default-scratch` on a study of ``seed``."""
    return variant_recipe("default", split="trajectory", seed=seed, epochs=epochs, patience=patience)


def geomean_ratio(rows: dict, model: str) -> dict:
    """This factor's MSE over ``model``'s, geometric mean over the studies that have both."""
    ratios = {n: r["mse_sum_mm2"] / r[f"{model}_mse_sum_mm2"] for n, r in rows.items() if r[f"{model}_mse_sum_mm2"]}
    mean = math.exp(sum(math.log(v) for v in ratios.values()) / len(ratios)) if ratios else None
    return {"value": mean, "studies": sorted(ratios)}


def chosen_studies(ap: argparse.ArgumentParser, a: argparse.Namespace) -> tuple:
    """The size (--quick or the full one) and the names of --studies; an argparse error for an unknown one."""
    names = a.studies.split(",")
    unknown = [n for n in names if n not in STUDIES]
    if unknown:
        ap.error(f"unknown study {unknown[0]!r}; choose from {', '.join(STUDIES)}")
    return (QUICK if a.quick else FULL), names


def _mm2(value: float | None) -> str:
    return "not run with today's recipe" if value is None else f"{value:.1f} mm²"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="benchmarks/accuracy.py's --work")
    ap.add_argument("--studies", default="mixed-1,mixed-2", help="comma-separated subset of: " + ", ".join(STUDIES))
    ap.add_argument("--factor", type=int, default=3, help="box factor of TipNet's luma (the default's is 4)")
    ap.add_argument("--quick", action="store_true", help="accuracy.py --quick's studies and epochs")
    a = ap.parse_args(argv)
    size, names = chosen_studies(ap, a)
    if a.factor < 1:
        ap.error("--factor must be at least 1")
    rows = {}
    for name in names:
        root = a.work / size.name / name
        if not (root / "study").is_dir():
            ap.error(f"{root / 'study'} is missing: run benchmarks/accuracy.py --work {a.work} --studies {name} first")
        r = rows[name] = study_row(root, STUDIES[name].seed, a.factor, size.default_epochs, size.default_patience)
        base = r["default_mse_sum_mm2"]
        print(f"{name:8s} luma/{a.factor} {r['mse_sum_mm2']:7.1f} mm²  default (luma/4) {_mm2(base)}  "
              f"SimpleCNN {_mm2(r['simplecnn_mse_sum_mm2'])}", flush=True)
    print(json.dumps({"benchmark": "luma_resolution", "factor": a.factor, "size": size.name,
                      **{f"geomean_ratio_to_{m}": geomean_ratio(rows, m) for m in ("default", "simplecnn")},
                      "studies": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
