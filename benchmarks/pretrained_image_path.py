"""TipNet's image path pretrained on a twin corpus, then the default trained on each of the accuracy
benchmark's studies from it, judged on the same unseen takes beside the benchmark's own runs.

    python benchmarks/pretrained_image_path.py --work W --corpus C [--studies mixed-1,mixed-2]
                                               [--corpus-seeds 101,102,103,104] [--quick]

The corpus: one study per seed (24 takes x 12 s, the conditions mixed, the marker on), each with
its own three builds. None of its seeds is a benchmark study's, so the studies it is judged on have
seeds and builds it never saw (the script refuses a seed they use). Its takes are prepared into one
dataset (the colour cache at 32x32: TipNet reads the luma alone), and vision first
(tipsense.learn.vision_first) fits the default's image path (trunk and camera-only head) to every
frame of every take. Then each study trains the default recipe as the benchmark does (at most 20
epochs, patience 6, the study's seed), with that image path in place of a random one: vision first
runs as always, from the pretrained weights (tipsense.learn.pretrain; `tipsense pretrain` and
`tipsense train --image-path-init` on the command line). The benchmark's own default, trained from a
random start with the same recipe otherwise, is shown beside it.

W is benchmarks/accuracy.py's --work after it ran those studies. Writes C/c<seed>/ (studies),
C/dataset/, C/image_path.safetensors, and per study W/<size>/<study>/run-pretrained/ and
evaluate-pretrained.json, each skipped when present, so an interrupted run resumes. Prints one
line per study and one JSON line last.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from accuracy import STUDIES
from cli_steps import Steps
from luma_resolution import _mm2, benchmark_figures, chosen_studies, geomean_ratio, recipe_for

from tipsense.fsutil import write_text_atomic
from tipsense.learn.evaluate import evaluate_run
from tipsense.learn.pretrain import pretrain_image_path
from tipsense.learn.train import train

CORPUS_TAKES, CORPUS_SECONDS = 24, 12.0
PRETRAIN_SEED = 100


def make_corpus(steps: Steps, corpus: Path, seeds: list[int], takes: int, seconds: float, size: str) -> Path:
    """Simulate one study per seed and prepare them all into one dataset (resumable steps)."""
    studies = tuple(steps.folder(corpus / f"c{seed}", steps.cli(
        "simulate", "--out", corpus / f"c{seed}", "--trajectories", takes, "--seconds", seconds, "--seed", seed,
        "--size", size, "--workers", 1), f"corpus: simulate seed {seed}") for seed in seeds)
    return steps.folder(corpus / "dataset", steps.cli("prepare", *studies, "--out", corpus / "dataset", "--size", "32x32",
                                                      "--no-progress"), "corpus: prepare", after=studies)


def study_row(root: Path, seed: int, weights: Path, epochs: int, patience: int) -> dict:
    run, scored = root / "run-pretrained", root / "evaluate-pretrained.json"
    t0 = time.perf_counter()
    if not run.exists():
        recipe = dataclasses.replace(recipe_for(seed, epochs, patience), image_path_init=str(weights))
        train(root / "dataset", run, model="tipnet", recipe=recipe, progress=False)
    if not scored.exists():
        write_text_atomic(scored, json.dumps(evaluate_run(run)))
    mine = json.loads(scored.read_text())
    row = {"mse_sum_mm2": mine["mse_sum_mm2"], "mse_mm2": mine["mse_mm2"], "coverage": mine.get("coverage"),
           "by_condition": {c: m["mse_sum_mm2"] for c, m in mine.get("by_condition", {}).items()},
           "by_take": {t: m["mse_sum_mm2"] for t, m in mine.get("per_trajectory", {}).items()},
           "seconds": round(time.perf_counter() - t0, 1)}
    return row | benchmark_figures(root, run)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="benchmarks/accuracy.py's --work")
    ap.add_argument("--corpus", type=Path, required=True, help="folder for the corpus and the pretrained weights")
    ap.add_argument("--studies", default="mixed-1,mixed-2", help="comma-separated subset of: " + ", ".join(STUDIES))
    ap.add_argument("--corpus-seeds", default="101,102,103,104")
    ap.add_argument("--pretrain-epochs", type=int, default=6)
    ap.add_argument("--quick", action="store_true", help="accuracy.py --quick's studies and epochs, a small corpus")
    a = ap.parse_args(argv)
    size, names = chosen_studies(ap, a)
    seeds = [int(v) for v in a.corpus_seeds.split(",")]
    seen = sorted(set(seeds) & {s.seed for s in STUDIES.values()})
    if seen:
        ap.error(f"--corpus-seeds {seen} are benchmark studies' seeds: the corpus must not hold their builds")
    for name in names:
        if not (a.work / size.name / name / "dataset").is_dir():
            ap.error(f"{a.work / size.name / name / 'dataset'} is missing: run benchmarks/accuracy.py --work {a.work} "
                     f"--studies {name} first")
    takes, seconds = (size.takes, size.seconds) if a.quick else (CORPUS_TAKES, CORPUS_SECONDS)
    data = make_corpus(Steps(), a.corpus, seeds, takes, seconds, size.size)
    weights = a.corpus / "image_path.safetensors"
    if not weights.exists():
        pretrain_image_path(data, weights, epochs=a.pretrain_epochs, seed=PRETRAIN_SEED)
    rows = {}
    for name in names:
        r = rows[name] = study_row(a.work / size.name / name, STUDIES[name].seed, weights,
                                   size.default_epochs, size.default_patience)
        print(f"{name:8s} pretrained {r['mse_sum_mm2']:7.1f} mm²  default from scratch {_mm2(r['default_mse_sum_mm2'])}  "
              f"SimpleCNN {_mm2(r['simplecnn_mse_sum_mm2'])}", flush=True)
    print(json.dumps({"benchmark": "pretrained_image_path", "size": size.name, "corpus_seeds": seeds,
                      **{f"geomean_ratio_to_{m}": geomean_ratio(rows, m) for m in ("default", "simplecnn")},
                      "studies": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
