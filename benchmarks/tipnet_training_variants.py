"""TipNet's training choices, measured: each variant trained on the same dataset and split and
scored on the unseen test takes (Euclidean MSE, by condition, and the sigmas' coverage).

    python benchmarks/tipnet_training_variants.py --data DATASET [--variants default,servo-noise-off,...]
                                                  [--seeds 0,1,2] [--epochs 20] [--patience 8] [--out DIR]

Where models_ablation.py varies the architecture, this varies how TipNet is trained: the servo
angle's per-window noise, the dropped runs of frames that teach coasting, the appearance
features, the input standardisation, the average of the weights, vision first. A variant is the
default recipe with some fields replaced (``dataclasses.replace`` of tipsense.learn.recipe's
TipNetRecipe), so its model.json records what it changed. With several seeds (each its own split
and initialisation) every variant runs on every seed, and each variant's geometric-mean MSE ratio
to the default over the seeds is reported: single runs on studies this small move 2-3x. Prints one
line per run and one JSON line last. What lost and was deleted is in docs/experiments.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tipsense.learn.evaluate import evaluate_run
from tipsense.learn.recipe import TipNetRecipe
from tipsense.learn.train import train

SOFTARGMAX_TRUNK = {"stem": "patch4", "widths": [16, 32, 32], "strides": [4, 2, 1], "max_pools": None, "spatial": "softargmax"}
POOLED_CONV5 = {"stem": "conv", "widths": [8, 16, 32], "strides": [2, 1, 1], "max_pools": [2, 2, 2], "spatial": "flat"}
# the default until 2026-12-24: a 4x4 patch stem (no max after it), 8/16/32 channels; and at 16/32/64
PATCH4 = {"stem": "patch4", "widths": [8, 16, 32], "strides": [4, 1, 1], "max_pools": [1, 2, 2], "spatial": "flat"}
WIDE = {**PATCH4, "widths": [16, 32, 64]}

# name -> the TipNetRecipe fields it replaces (arch: TipNet options over the default's)
VARIANTS: dict[str, dict] = {
    "default": {},
    "servo-noise-low": {"servo_gain_sd": 0.02, "servo_offset_sd_deg": 1.0},
    "servo-noise-off": {"servo_gain_sd": 0.0, "servo_offset_sd_deg": 0.0},
    "servo-noise-high": {"servo_gain_sd": 0.16, "servo_offset_sd_deg": 8.0},  # twice the default's
    "no-dropped-runs": {"coast_share": 0.0},
    "no-appearance": {"arch": {"appearance": False}},
    "image-norm": {"arch": {"input_norm": "image"}},  # each image standardised on its own
    "jitter-0.4": {"jitter": 0.4},
    "lr-1e-3": {"lr": 1e-3},
    "no-ema": {"ema_decay": 0.0},  # the raw weights of the best epoch, no average
    "ema-0.97": {"ema_decay": 0.97},
    "window-64": {"window": 64, "burn_in": 16},
    "no-temporal": {"temporal": "none"},  # each frame alone (still both cameras and the servo)
    "one-camera": {"cameras": ("cam0",)},
    "no-servo": {"servo": False},  # the vision-only variant (`train --no-servo`)
    "servo-angle": {"arch": {"servo_history": False}},  # the present angle instead of its recent past
    "stop-on-mse": {"stop_on": "mse"},  # early stopping on the position alone
    # the former strided trunk, and the default's trunk at half its channels (8/16/32)
    "softargmax": {"arch": SOFTARGMAX_TRUNK},
    "no-servo-softargmax": {"servo": False, "arch": SOFTARGMAX_TRUNK},
    "pooled-conv5": {"arch": POOLED_CONV5},
    "no-servo-pooled-conv5": {"servo": False, "arch": POOLED_CONV5},
    "batch-2": {"batch_size": 2},  # windows of 2 a step: 4x the steps of an epoch
    # the default's camera-only estimate and gate, and its vision first, one at a time
    "pooled": {"arch": {"fusion": "single"}, "vision_first_epochs": 0},  # the default before both
    "no-vision-first": {"vision_first_epochs": 0},  # the gate, trained with the windows alone
    "single-fusion": {"arch": {"fusion": "single"}},  # vision first, no camera-only estimate
    "vision-first-5": {"vision_first_epochs": 5},
    "vision-first-8": {"vision_first_epochs": 8},  # as many epochs as the benchmark gives SimpleCNN
    "vision-first-30": {"vision_first_epochs": 30},  # the frozen image path fitted for longer
    "expert-weight-0.5": {"expert_weight": 0.5},
    # the image path: the former patch-stem trunk, at its channels and twice them (with two cameras or one)
    "patch4": {"arch": PATCH4},
    "wide": {"arch": WIDE},
    "one-camera-wide": {"cameras": ("cam0",), "arch": WIDE},
    # the last map read at 15x11 (no max after the last layer), as SimpleCNN reads its 14x14
    "map-15x11": {"arch": {"max_pools": [2, 2, 1]}},
}


def variant_recipe(name: str, *, split: str, seed: int, epochs: int, patience: int) -> TipNetRecipe:
    """The default recipe of a run of this benchmark with ``name``'s fields replaced."""
    # from a random image path: the variants change the trunk the shipped one was pretrained for,
    # and what is compared is what the rest of the recipe does (as these runs always did)
    base = TipNetRecipe(split=split, seed=seed, epochs=epochs, patience=patience, image_path_init="random")
    return dataclasses.replace(base, **VARIANTS[name])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seeds", default="0", help="comma-separated split and initialisation seeds")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--patience", type=int, default=8, help="early stopping patience (train's default)")
    ap.add_argument("--split", default="trajectory", choices=["trajectory", "time"],
                    help="trajectory: takes drawn by the seed; time: the last takes are the test")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant {unknown[0]!r}; choose from {', '.join(VARIANTS)}")
    out = args.out or Path(tempfile.mkdtemp(prefix="tipnet_variants_"))
    seeds = [int(v) for v in args.seeds.split(",")]
    rows = []
    for seed in seeds:
        for name in names:
            recipe = variant_recipe(name, split=args.split, seed=seed, epochs=args.epochs, patience=args.patience)
            run = out / f"{name}_seed{seed}"
            t0 = time.perf_counter()
            train(args.data, run, model="tipnet", recipe=recipe, progress=False)
            r = evaluate_run(run)
            best = json.loads((run / "model.json").read_text())["training"]["best_epoch"]
            row = {"name": name, "seed": seed, "mse_sum_mm2": r["mse_sum_mm2"],
                   "by_condition": {c: m["mse_sum_mm2"] for c, m in r.get("by_condition", {}).items()},
                   "coverage": r.get("coverage"), "best_epoch": best, "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(f"seed {seed} {name:18s} {row['mse_sum_mm2']:8.1f} mm²  "
                  + "  ".join(f"{c} {v:.1f}" for c, v in row["by_condition"].items()) + f"  best epoch {best}", flush=True)
    ratios = {}
    if "default" in names:
        base = {r["seed"]: r["mse_sum_mm2"] for r in rows if r["name"] == "default"}
        for name in names:
            mine = {r["seed"]: r["mse_sum_mm2"] for r in rows if r["name"] == name}
            ratios[name] = float(np.exp(np.mean([np.log(mine[k] / base[k]) for k in seeds])))
            print(f"{name:18s} geometric-mean MSE ratio to default over seeds {seeds}: {ratios[name]:.2f}")
    print(json.dumps({"benchmark": "tipnet_training_variants", "data": str(args.data), "seeds": seeds,
                      "ratio_to_default": ratios, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
