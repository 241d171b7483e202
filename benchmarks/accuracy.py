"""The standing accuracy benchmark (issue 27): the default estimator, SimpleCNN with the seed's
recipe and the `servo-history` and `mean` baselines on six twin studies of 30 takes x 15 s, each
judged on its unseen test takes (trajectory split).

    python benchmarks/accuracy.py --work DIR --out DIR [--studies mixed-0,payload,...] [--quick]
                                  [--threads 2] [--takes N --seconds S --size WxH]

Studies: three seeds with the conditions mixed, one of payloads only, one of pushes only, one of
free takes (the base marker on, as in the seed). Per study and model: Euclidean and per-axis MSE,
the same by recording condition, orientation error, under-reach above 45 deg of bend (the mean
signed x error there, benchmarks/under_reach.py), 68/95 % interval coverage; and the ratios
default / SimpleCNN and default / servo-history with their geometric mean over the studies. The
default is also trained from a random image path (`default-scratch`, `--image-path-init random`):
what the weights tipsense ships, pretrained on a twin corpus of other seeds and builds, are worth.

Every step (simulate, prepare, train, evaluate, baseline) runs the `tipsense` CLI into its own
folder or JSON file under --work/<size>/<study>/ and is skipped when complete, so an interrupted
run resumes. Writes accuracy.md and accuracy.png under --out; prints one JSON line last.
--quick: five short small takes per study and a couple of epochs, to check the chain in minutes.
The full size is hours on 2 CPU cores (the report lists each step's wall time).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from accuracy_report import write_report
from cli_steps import BENCHMARKS, StepFailed, Steps


@dataclass(frozen=True)
class Study:
    seed: int
    conditions: str
    marker: bool = True


STUDIES: dict[str, Study] = {
    "mixed-0": Study(seed=0, conditions="free,contact,payload,push"),
    "mixed-1": Study(seed=1, conditions="free,contact,payload,push"),
    "mixed-2": Study(seed=2, conditions="free,contact,payload,push"),
    "payload": Study(seed=3, conditions="payload"),
    "push": Study(seed=4, conditions="push"),
    "free": Study(seed=5, conditions="free", marker=True),
}


@dataclass(frozen=True)
class Size:
    name: str
    takes: int
    seconds: float
    size: str
    default_epochs: int
    default_patience: int
    simplecnn_epochs: int
    simplecnn_patience: int


# The demo's recipes (tipsense.demo.DemoConfig): the default up to 20 epochs with patience 6,
# SimpleCNN (the seed's network) up to 8 epochs stopping after 3 without a better validation MSE.
FULL = Size("full", takes=30, seconds=15.0, size="480x360", default_epochs=20, default_patience=6,
            simplecnn_epochs=8, simplecnn_patience=3)
QUICK = Size("quick", takes=5, seconds=4.0, size="96x72", default_epochs=2, default_patience=2,
             simplecnn_epochs=1, simplecnn_patience=1)

# the default, SimpleCNN, and the default with its image path started from random instead of the
# weights tipsense ships (pretrained on a twin corpus whose seeds no study here uses); in the order trained
NETWORKS = ("default", "simplecnn", "default-scratch")
BASELINES = ("servo-history", "mean")
MODELS = NETWORKS + BASELINES
UNDER_REACH_ABOVE_DEG = 45.0
RATIOS_TO = ("simplecnn", "servo-history", "default-scratch")  # the default's MSE over each of these


def train_args(model: str, size: Size, seed: int) -> list[str]:
    if model in ("default", "default-scratch"):
        return ["--epochs", size.default_epochs, "--patience", size.default_patience, "--seed", seed,
                *(["--image-path-init", "random"] if model == "default-scratch" else [])]
    return ["--model", "simplecnn", "--jitter", "0.2", "--normalize", "--epochs", size.simplecnn_epochs,
            "--patience", size.simplecnn_patience, "--seed", seed]


def summarise(result: dict) -> dict:
    """The figures the table reports, from an `evaluate --json` or `baseline --json` object."""
    ori = result.get("orientation_deg") or {}
    return {"n_frames": result["n_frames"], "mse_sum_mm2": result["mse_sum_mm2"], "mse_mm2": result["mse_mm2"],
            "euclid_mm": result["euclid_mm"], "orientation_deg": ori.get("mean"),
            "coverage": result.get("coverage"),
            "orientation_coverage": (result.get("uncertainty") or {}).get("orientation_coverage"),
            "by_condition": {c: {"n_frames": m["n_frames"], "mse_sum_mm2": m["mse_sum_mm2"], "mse_mm2": m["mse_mm2"]}
                             for c, m in (result.get("by_condition") or {}).items()},
            "by_take": {t: m["mse_sum_mm2"] for t, m in (result.get("per_trajectory") or {}).items()}}


def run_study(steps: Steps, root: Path, name: str, study: Study, size: Size) -> dict:
    """Every step of one study; returns its models' figures and ratios."""
    sim = steps.folder(root / "study", steps.cli(
        "simulate", "--out", root / "study", "--trajectories", size.takes, "--seconds", size.seconds,
        "--seed", study.seed, "--size", size.size, "--conditions", study.conditions,
        "--marker" if study.marker else "--no-marker"), f"{name}: simulate")
    data = steps.folder(root / "dataset", steps.cli("prepare", sim, "--out", root / "dataset", "--no-progress"),
                        f"{name}: prepare", after=(sim,))
    models: dict[str, dict] = {}
    for model in NETWORKS:
        run = steps.folder(root / f"run-{model}", steps.cli("train", data, "--out", root / f"run-{model}",
                                                            *train_args(model, size, study.seed)),
                           f"{name}: train {model}", after=(data,))
        models[model] = summarise(steps.json(root / f"evaluate-{model}.json", steps.cli(
            "evaluate", run, "--json", "--no-report"), f"{name}: evaluate {model}", after=(run,)))
        reach = steps.json(root / f"under-reach-{model}.json", [
            sys.executable, str(BENCHMARKS / "under_reach.py"), str(run), "--above", str(UNDER_REACH_ABOVE_DEG),
            "--study", str(sim)], f"{name}: under-reach {model}", after=(run,))["rows"][0]
        models[model]["under_reach"] = {"above_deg": UNDER_REACH_ABOVE_DEG, "frames": reach["frames"],
                                        "mean_signed_x_mm": reach["mean_signed_x_mm"]}
    # The baselines are fitted and judged on the default's split (the same test takes).
    for method in BASELINES:
        models[method] = summarise(steps.json(root / f"baseline-{method}.json", steps.cli(
            "baseline", data, "--method", method, "--run", root / "run-default", "--json"), f"{name}: baseline {method}",
            after=(root / "run-default",)))
    default = models["default"]["mse_sum_mm2"]
    ratios = {f"default/{m}": default / models[m]["mse_sum_mm2"] for m in RATIOS_TO}
    split = json.loads((root / "run-default" / "split.json").read_text())
    return {"seed": study.seed, "conditions": study.conditions, "marker": study.marker,
            "takes": {part: len(split[part]) for part in ("train", "val", "test")}, "test_takes": split["test"],
            "models": models, "ratios": ratios, "step_seconds": step_times(steps, root)}


def step_times(steps: Steps, root: Path) -> dict[str, float | None]:
    names = ["study", "dataset", *(f"run-{m}" for m in NETWORKS)]
    times = {n: steps.step_seconds(root / n) for n in names}
    for path in sorted(root.glob("*.json")):
        if not path.name.endswith(".done.json"):
            times[path.stem] = steps.step_seconds(path)
    return times


def geometric_mean(values: list[float]) -> float | None:
    values = [v for v in values if v is not None and v > 0 and math.isfinite(v)]
    return math.exp(sum(map(math.log, values)) / len(values)) if values else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for studies, datasets and runs (kept; reruns resume)")
    ap.add_argument("--out", type=Path, required=True, help="folder for accuracy.md and accuracy.png")
    ap.add_argument("--studies", default=",".join(STUDIES), help="comma-separated subset of: " + ", ".join(STUDIES))
    ap.add_argument("--quick", action="store_true", help=f"{QUICK.takes} takes x {QUICK.seconds:g} s at {QUICK.size}, "
                                                         "a couple of epochs: checks the chain, measures nothing")
    ap.add_argument("--takes", type=int, default=None, help="takes per study (overrides the size's)")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per take (overrides the size's)")
    ap.add_argument("--size", default=None, help="camera resolution WxH (overrides the size's)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of each training and evaluation")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    a = ap.parse_args(argv)
    work, out = a.work.resolve(), a.out.resolve()  # the runs record their dataset's path
    names = [s.strip() for s in a.studies.split(",") if s.strip()]
    unknown = [s for s in names if s not in STUDIES]
    if unknown or not names:
        ap.error(f"unknown study {', '.join(unknown) or '(none given)'}; choose from {', '.join(STUDIES)}")
    size = QUICK if a.quick else FULL
    overrides = {k: v for k, v in (("takes", a.takes), ("seconds", a.seconds), ("size", a.size)) if v is not None}
    if overrides:
        size = replace(size, name=size.name + "-" + "-".join(f"{k}{v}" for k, v in overrides.items()), **overrides)
    if size.takes < 3:
        ap.error("--takes must be at least 3: the trajectory split needs a take in each of train, val and test")
    steps = Steps(threads=a.threads, verbose=not a.quiet)
    t0 = time.perf_counter()
    results = {}
    for i, name in enumerate(names, 1):
        steps.say(f"[{i}/{len(names)}] study {name} ({size.takes} takes x {size.seconds:g} s at {size.size})")
        try:
            results[name] = run_study(steps, work / size.name / name, name, STUDIES[name], size)
        except StepFailed as e:
            print(f"accuracy: {e}", file=sys.stderr)
            return 1
    geomean = {f"default/{m}": geometric_mean([r["ratios"][f"default/{m}"] for r in results.values()])
               for m in RATIOS_TO}
    summary = {"benchmark": "accuracy", "size": {"name": size.name, "takes": size.takes, "seconds": size.seconds,
                                                 "camera": size.size}, "studies": results, "geomean": geomean,
               "seconds": time.perf_counter() - t0, "seconds_in_steps": steps.seconds}
    md, png = write_report(out, summary)
    summary["report"], summary["plot"] = str(md), str(png)
    print(md.read_text())
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
