"""How much of each pose axis the twin's pictures let a learner recover (issue 26): on the unseen
takes of a simulated study, the MSE of an untuned model as a share of the `mean` baseline's MSE
(1 = nothing learnt, 0 = perfect), per axis (x, y, z and the tip's rotation vector relative to
the base, in degrees), for cam0 alone, cam1 alone, both cameras, and the servo history alone.

    python benchmarks/observability.py --work DIR [--takes 60] [--seconds 15] [--size 480x360]
                                       [--seed 7] [--out DIR] [--quick] [--learners trees,network]
    python benchmarks/observability.py --data DATASET --out DIR [--seed 7]

The study is simulated and prepared through the `tipsense` CLI (resumable steps under --work), or
``--data`` names a prepared dataset with both cameras and a servo log (a twin study prepared
before, or a rig's own recordings). Two learners read the dataset's files (frames.parquet,
cache/luma.npy): ``trees``, each camera's grey frame block-averaged to about 24x18 pixels, PCA
fitted on the training takes, and one gradient-boosted tree ensemble (scikit-learn, default
settings) per axis; ``network``, TipNet's image path trained frame by frame on the six axes at
the luma cache's resolution (observability_cnn.py). The servo history (trees only) is a set of
lagged servo angles over the last 2 s built from frames.parquet's servo_deg. Takes are split by
trajectory (a fifth of them, at least one, held out; seeded), the learners fit on the rest.
Prints a markdown table (also written to --out/observability.md) and one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from sklearn.decomposition import PCA
from sklearn.ensemble import HistGradientBoostingRegressor
from threadpoolctl import threadpool_limits

from cli_steps import StepFailed, Steps
from tipsense.fsutil import write_text_atomic

AXES = ("x", "y", "z", "rot_x", "rot_y", "rot_z")
FEATURE_SETS = ("cam0", "cam1", "both", "servo history")
PICTURE_SETS = ("cam0", "cam1", "both")  # what the network learner reads
LEARNERS = ("trees", "network")
SERVO_LAGS_S = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0)
GRID_WIDTH = 24  # pixels across after block-averaging: enough for the slits' layout, few enough for PCA
PCA_COMPONENTS = 40


def grey_features(data: Path, rows: np.ndarray) -> np.ndarray:
    """Flattened block-averaged grey frames of the given cache rows (cache/luma.npy, else the
    mean of cache/images.npy's channels)."""
    luma = data / "cache" / "luma.npy"
    frames = np.load(luma if luma.exists() else data / "cache" / "images.npy", mmap_mode="r")
    h, w = frames.shape[1:3]
    f = max(1, w // GRID_WIDTH)
    out = []
    for start in range(0, len(rows), 2048):  # a chunk at a time: the cache is memory-mapped
        block = np.asarray(frames[rows[start:start + 2048]], np.float32)
        if block.ndim == 4:
            block = block.mean(axis=3)
        block = block[:, : h // f * f, : w // f * f].reshape(len(block), h // f, f, w // f, f).mean(axis=(2, 4))
        out.append(block.reshape(len(block), -1))
    return np.concatenate(out)


def servo_features(take: pd.DataFrame) -> np.ndarray:
    """The servo angle at each frame and at fixed lags before it, and the changes over each lag."""
    t, deg = take["t"].to_numpy(float), take["servo_deg"].to_numpy(float)
    lagged = np.stack([np.interp(t - lag, t, deg) for lag in SERVO_LAGS_S], axis=1)
    return np.concatenate([lagged, lagged[:, :1] - lagged[:, 1:]], axis=1)


def paired_frames(frames: pd.DataFrame, fps: float) -> pd.DataFrame:
    """cam0's labelled frames, each with the cache row of cam1's nearest frame (within half a
    frame period); frames without such a partner are dropped."""
    cam0 = frames[(frames["camera"] == "cam0") & frames["valid"]].sort_values("t")
    cam1 = frames[frames["camera"] == "cam1"][["trajectory", "t", "cache_index"]].sort_values("t")
    joined = pd.merge_asof(cam0, cam1.rename(columns={"cache_index": "cache_index_cam1"}), on="t", by="trajectory",
                           direction="nearest", tolerance=0.5 / fps)
    return joined.dropna(subset=["cache_index_cam1"]).sort_values(["trajectory", "frame_index"]).reset_index(drop=True)


def targets(frames: pd.DataFrame) -> np.ndarray:
    rotvec = np.degrees(Rotation.from_quat(frames[["qx", "qy", "qz", "qw"]].to_numpy(float)).as_rotvec())
    return np.concatenate([frames[["x", "y", "z"]].to_numpy(float), rotvec], axis=1)


def split_takes(takes: list[str], seed: int) -> tuple[list[str], list[str]]:
    perm = [takes[i] for i in np.random.default_rng(seed).permutation(len(takes))]
    n_test = max(1, round(0.2 * len(takes)))
    return sorted(perm[n_test:]), sorted(perm[:n_test])


def observability(data: Path, seed: int, threads: int = 1, learners: tuple[str, ...] = LEARNERS) -> dict:
    """Per learner, feature set and axis, test MSE over the mean baseline's test MSE (None for an
    axis that does not move on the test takes), the learners on ``threads`` threads."""
    # Bounded: OpenMP's threads spin-waiting on a machine shared with other jobs crawl (20x here).
    with threadpool_limits(threads):
        return _observability(data, seed, learners, threads)


def _observability(data: Path, seed: int, learners: tuple[str, ...], threads: int) -> dict:
    info = json.loads((data / "meta" / "info.json").read_text())
    frames = pd.read_parquet(data / "frames.parquet")
    if "cam1" not in set(frames["camera"]) or "servo_deg" not in frames:
        sys.exit(f"{data / 'frames.parquet'}: needs cam1 frames and a servo_deg column (a twin study has both)")
    paired = paired_frames(frames, float(info["fps"]))
    takes = sorted(paired["trajectory"].unique())
    if len(takes) < 3:
        sys.exit(f"{data}: {len(takes)} takes with labelled frames; the observability study needs at least 3")
    train_takes, test_takes = split_takes(takes, seed)
    is_train = paired["trajectory"].isin(train_takes).to_numpy()
    y = targets(paired)
    baseline_mse = ((y[~is_train] - y[is_train].mean(axis=0)) ** 2).mean(axis=0)

    def shares(pred: np.ndarray) -> dict:
        mse = ((pred - y[~is_train]) ** 2).mean(axis=0)
        # An axis that does not move on the test takes has nothing to recover: no share.
        return {axis: float(mse[k] / baseline_mse[k]) if baseline_mse[k] > 1e-12 else None for k, axis in enumerate(AXES)}

    rows = {}
    if "trees" in learners:
        for name, X in tree_features(data, paired, is_train, seed).items():
            rows[name] = shares(np.stack([HistGradientBoostingRegressor(random_state=seed).fit(X[is_train], y[is_train, k])
                                          .predict(X[~is_train]) for k in range(len(AXES))], axis=1))
    if "network" in learners:
        import torch  # the trees need none of it
        from observability_cnn import fit_and_predict, luma_frames

        torch.set_num_threads(threads)
        pictures = {"cam0": luma_frames(data, paired["cache_index"].to_numpy(int)),
                    "cam1": luma_frames(data, paired["cache_index_cam1"].to_numpy(int))}
        for name in PICTURE_SETS:
            x = np.stack([pictures["cam0"], pictures["cam1"]] if name == "both" else [pictures[name]], axis=1)
            rows[f"{name}, network"] = shares(fit_and_predict(x, y, is_train, seed))
    return {"shares": rows, "mean_baseline_mse": dict(zip(AXES, map(float, baseline_mse))),
            "train_takes": train_takes, "test_takes": test_takes,
            "frames": {"train": int(is_train.sum()), "test": int((~is_train).sum())}}


def tree_features(data: Path, paired: pd.DataFrame, is_train: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """The trees' inputs per feature set: each camera's thumbnail reduced by PCA (fitted on the
    training frames), both cameras' side by side, the servo history."""
    reduced = {}
    for cam, col in (("cam0", "cache_index"), ("cam1", "cache_index_cam1")):
        px = grey_features(data, paired[col].to_numpy(int))
        pca = PCA(n_components=min(PCA_COMPONENTS, int(is_train.sum()) - 1, px.shape[1]), random_state=seed)
        reduced[cam] = pca.fit(px[is_train]).transform(px)
    return {"cam0": reduced["cam0"], "cam1": reduced["cam1"], "both": np.hstack([reduced["cam0"], reduced["cam1"]]),
            "servo history": np.concatenate([servo_features(g) for _, g in paired.groupby("trajectory", sort=True)])}


def table(result: dict) -> str:
    head = "| features | " + " | ".join(AXES) + " |"
    lines = [head, "|---" * (len(AXES) + 1) + "|"]
    for name, share in result["shares"].items():
        lines.append(f"| {name} | " + " | ".join("–" if share[a] is None else f"{share[a]:.2f}" for a in AXES) + " |")
    base = result["mean_baseline_mse"]
    lines.append("| (`mean` baseline's MSE, mm² / deg²) | " + " | ".join(f"{base[a]:.1f}" for a in AXES) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="folder for the study and dataset (kept; reruns resume)")
    ap.add_argument("--data", type=Path, default=None, help="a prepared dataset to measure instead of simulating one")
    ap.add_argument("--out", type=Path, default=None, help="folder for observability.md (default: --work)")
    ap.add_argument("--learners", default=",".join(LEARNERS), help="comma-separated subset of: " + ", ".join(LEARNERS))
    ap.add_argument("--takes", type=int, default=None, help="takes in the study (default 60; --quick 8)")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per take (default 15; --quick 4)")
    ap.add_argument("--size", default=None, help="camera resolution WxH (default 480x360; --quick 96x72)")
    ap.add_argument("--conditions", default="free,contact,payload,push", help="conditions mixed over the takes")
    ap.add_argument("--seed", type=int, default=7, help="the study's seed, also the split's and the learner's")
    ap.add_argument("--quick", action="store_true", help="a small study to check the chain; measures little")
    ap.add_argument("--threads", type=int, default=2, help="threads of the CLI steps and of the learner")
    a = ap.parse_args(argv)
    takes = a.takes or (8 if a.quick else 60)
    seconds = a.seconds or (4.0 if a.quick else 15.0)
    size = a.size or ("96x72" if a.quick else "480x360")
    learners = tuple(x for x in a.learners.split(",") if x)
    if takes < 3:
        ap.error("--takes must be at least 3")
    if not learners or any(x not in LEARNERS for x in learners):
        ap.error(f"--learners: choose from {', '.join(LEARNERS)}")
    if (a.work is None) == (a.data is None):
        ap.error("give --work (simulate a study) or --data (a prepared dataset)")
    if a.data is not None and a.out is None:
        ap.error("--data needs --out")
    out = (a.out or a.work).resolve()
    t0 = time.perf_counter()
    if a.data is not None:
        data = a.data.resolve()
        if not (data / "frames.parquet").is_file():
            ap.error(f"{data / 'frames.parquet'}: not found (--data wants a folder `tipsense prepare` wrote)")
        about = f"the dataset {data}"
    else:
        work = a.work.resolve() / f"observability-{takes}x{seconds:g}s-{size}-seed{a.seed}"
        steps = Steps(threads=a.threads)
        try:
            study = steps.folder(work / "study", steps.cli(
                "simulate", "--out", work / "study", "--trajectories", takes, "--seconds", seconds, "--seed", a.seed,
                "--size", size, "--conditions", a.conditions), "simulate")
            data = steps.folder(work / "dataset", steps.cli("prepare", study, "--out", work / "dataset", "--no-progress"),
                                "prepare", after=(study,))
        except StepFailed as e:
            print(f"observability: {e}", file=sys.stderr)
            return 1
        about = f"a {takes}-take study ({seconds:g} s, {size}, seed {a.seed}, {a.conditions})"
    t1 = time.perf_counter()
    print(f"  fitting {' and '.join(learners)} per feature set ...", file=sys.stderr, flush=True)
    result = observability(data, a.seed, a.threads, learners)
    result["seconds"] = {"study": t1 - t0, "learn": time.perf_counter() - t1}
    text = (f"Observability on {len(result['test_takes'])} unseen takes of {about}: test MSE as a share of the "
            "`mean` baseline's (1 = nothing learnt). rot_*: the tip's rotation vector relative to the base, "
            "degrees.\n\n" + table(result) + "\n")
    write_text_atomic(out / "observability.md", text)
    print(text)
    study = {"seconds_per_take": seconds, "size": size, "conditions": a.conditions} if a.data is None else {}
    print(json.dumps({"benchmark": "observability", "takes": len(result["train_takes"]) + len(result["test_takes"]),
                      "simulated": a.data is None, **study, "seed": a.seed, "learners": list(learners),
                      "dataset": str(data), **result,
                      "report": str(out / "observability.md")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
