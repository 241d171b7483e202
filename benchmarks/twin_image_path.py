"""The image path tipsense ships, rebuilt: a twin corpus simulated and prepared, and the default's
image path pretrained on every frame of it (tipsense.learn.pretrain), with the file compared with
the one in the package (tipsense.learn.pretrain.TWIN_IMAGE_PATH, what `image_path_init` "twin" loads).

    python benchmarks/twin_image_path.py --corpus C [--corpus-seeds SEED,...] [--install] [--quick]

The corpus: one study per seed (by default 101-108; 24 takes x 12 s at 480x360, the conditions
mixed, the marker on), each with its own three builds. None of its seeds is one of
benchmarks/accuracy.py's studies, so the studies the default is judged on have seeds and builds it
never saw (the script refuses a seed they use). Its takes are prepared into one dataset (the colour
cache at 32x32: TipNet reads the luma alone), and vision first fits the default's image path (trunk
and camera-only head) to every frame of every take for 6 epochs, seed 100. What the weights are
worth is benchmarks/accuracy.py's `default` against `default-scratch`.

Writes C/c<seed>/ (studies), C/dataset/ and C/image_path.safetensors, each skipped when present, so
an interrupted run resumes; --install then copies the file into the package (atomically).
--quick: a corpus of accuracy.py --quick's size, to check the chain (never to install). Prints one
JSON line last.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from accuracy import FULL, QUICK, STUDIES
from cli_steps import Steps

from tipsense.fsutil import atomic_file
from tipsense.learn.pretrain import TWIN_IMAGE_PATH, file_sha256, pretrain_image_path, pretrained_summary

CORPUS_SEEDS = tuple(range(101, 109))  # eight studies: 192 takes over 24 builds
CORPUS_TAKES, CORPUS_SECONDS = 24, 12.0
PRETRAIN_SEED, PRETRAIN_EPOCHS = 100, 6


def make_corpus(steps: Steps, corpus: Path, seeds: list[int], takes: int, seconds: float, size: str) -> Path:
    """Simulate one study per seed and prepare them all into one dataset (resumable steps)."""
    studies = tuple(steps.folder(corpus / f"c{seed}", steps.cli(
        "simulate", "--out", corpus / f"c{seed}", "--trajectories", takes, "--seconds", seconds, "--seed", seed,
        "--size", size, "--workers", 1), f"corpus: simulate seed {seed}") for seed in seeds)
    return steps.folder(corpus / "dataset", steps.cli("prepare", *studies, "--out", corpus / "dataset", "--size", "32x32",
                                                      "--no-progress"), "corpus: prepare", after=studies)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", type=Path, required=True, help="folder for the corpus and the pretrained weights")
    ap.add_argument("--corpus-seeds", default=",".join(map(str, CORPUS_SEEDS)))
    ap.add_argument("--install", action="store_true", help=f"copy the weights to {TWIN_IMAGE_PATH}")
    ap.add_argument("--quick", action="store_true", help="accuracy.py --quick's size: checks the chain")
    a = ap.parse_args(argv)
    seeds = [int(v) for v in a.corpus_seeds.split(",")]
    seen = sorted(set(seeds) & {s.seed for s in STUDIES.values()})
    if seen:
        ap.error(f"--corpus-seeds {seen} are benchmark studies' seeds: the corpus must not hold their builds")
    if a.quick and a.install:
        ap.error("--quick weights are a check of the chain, not weights to ship")
    size = QUICK if a.quick else FULL
    takes, seconds = (size.takes, size.seconds) if a.quick else (CORPUS_TAKES, CORPUS_SECONDS)
    data = make_corpus(Steps(), a.corpus, seeds, takes, seconds, size.size)
    weights = a.corpus / "image_path.safetensors"
    if not weights.exists():
        pretrain_image_path(data, weights, epochs=PRETRAIN_EPOCHS, seed=PRETRAIN_SEED)
    made, shipped = file_sha256(weights), file_sha256(TWIN_IMAGE_PATH) if TWIN_IMAGE_PATH.is_file() else None
    if a.install:
        with atomic_file(TWIN_IMAGE_PATH) as tmp:
            shutil.copyfile(weights, tmp)
    print(json.dumps({"benchmark": "twin_image_path", "corpus": str(a.corpus), "corpus_seeds": seeds,
                      "weights": str(weights), "sha256": made, "shipped_sha256": shipped,
                      "same_as_shipped": made == shipped, "installed": a.install,
                      "pretrain": pretrained_summary(weights)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
