"""The demo's report: what was simulated, how well the model does on unseen trajectories against
the baselines, how the live estimator tracked the truth, and how fast each stage runs."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from .document import Document  # noqa: E402
from .io.video import open_video  # noqa: E402


def _sample_frames(study: Path, out_png: Path, *, per_row: int = 4) -> Path:
    """A grid of camera frames: a few sessions (builds, lighting, wear) x both cameras, mid-take."""
    sessions = sorted(p for p in study.iterdir() if (p / "cam0.mp4").is_file())[:per_row]
    fig, axes = plt.subplots(2, len(sessions), figsize=(3.2 * len(sessions), 5.0), squeeze=False)
    for col, session in enumerate(sessions):
        for row, cam in enumerate(("cam0", "cam1")):
            reader = open_video(session / f"{cam}.mp4")
            target = max(reader.frame_count // 2, 1) if reader.frame_count else 60
            frame = None
            for index, _t, image in reader:
                frame = image
                if index >= target:
                    break
            ax = axes[row][col]
            if frame is not None:
                ax.imshow(frame)
            ax.set_title(f"{session.name} {cam}", fontsize=8)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png


def _live_plot(live: pd.DataFrame, out_png: Path) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(8, 5.5), sharex=True)
    t = live["t"] - live["t"].iloc[0]
    flash_t = t[live["flash"].to_numpy()] if "flash" in live else t[:0]
    for ax, axis in zip(axes, "xyz"):
        if len(flash_t):
            ax.axvspan(flash_t.min(), flash_t.max(), color="gold", alpha=0.3,
                       label="sync flash (no valid estimate)")
        ax.plot(t, live[axis], label="truth (simulator)", lw=1.3)
        ax.plot(t, live["p" + axis], label="live estimate (ONNX)", lw=0.9, ls="--", color="k")
        ax.set_ylabel(f"{axis} (mm)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since first frame (s)")
    fig.suptitle("Live estimator over an unseen test trajectory")
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def _error_rows(networks: dict, baselines: dict) -> list[list[object]]:
    def row(name: str, m: dict) -> list[object]:
        mse = m["mse_mm2"]
        ori = m.get("orientation_deg", {}).get("mean", "")
        return [name, mse["x"], mse["y"], mse["z"], m["mse_sum_mm2"],
                m["euclid_mm"]["mean"], m["euclid_mm"]["median"], m["euclid_mm"]["p95"], ori]

    labels = {"TipNet": "TipNet (default: both cameras, servo, recent past)", "SimpleCNN": "SimpleCNN (seed recipe)"}
    rows = [row(labels.get(name, name), m) for name, m in networks.items()]
    rows += [row(f"baseline: {name}", m) for name, m in baselines.items()]
    return rows


def _bend_plot(predictions: dict[str, pd.DataFrame], out_png: Path, *, step: float = 10.0) -> Path:
    """Mean Euclidean error and mean signed x error per bend bin, one line per network: a model
    that under-reaches at large bends shows a falling signed x error there."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, p in predictions.items():
        bend = p["bend_deg"].abs().to_numpy()
        err = p[["px", "py", "pz"]].to_numpy() - p[["x", "y", "z"]].to_numpy()
        bins = np.floor(bend / step) * step + step / 2
        df = pd.DataFrame({"bin": bins, "euclid": np.linalg.norm(err, axis=1), "dx": err[:, 0]}).groupby("bin").mean()
        axes[0].plot(df.index, df["euclid"], marker="o", label=name)
        axes[1].plot(df.index, df["dx"], marker="o", label=name)
    axes[0].set_ylabel("mean Euclidean error (mm)")
    axes[1].set_ylabel("mean signed x error (mm)")
    axes[1].axhline(0, color="k", lw=0.6)
    for ax in axes:
        ax.set_xlabel("|bend| (deg)")
        ax.legend(fontsize=8)
    fig.suptitle("Error against bend on the test trajectories")
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png


def _study_rows(out: Path, prep: dict) -> list[list[object]]:
    rows = []
    sessions = prep.get("sessions", {})
    for truth_file in sorted((out / "study").glob("*/truth/truth.json")):
        truth = json.loads(truth_file.read_text())
        name = truth_file.parent.parent.name
        sess, look = truth["session"], truth["session"]["look"]
        got = sessions.get(name, {})
        found = got.get("mocap_to_host_s")
        frames = got.get("frames", {})
        # prepare's own per-take error against the truth (the same subtraction, done once there).
        err_ms = got.get("truth_error_ms")
        if err_ms is None and found is not None:
            err_ms = (found - truth["mocap_to_host_s"]) * 1000
        rows.append([
            name, truth["build"]["name"], round(sess["wear"], 2), round(look["ambient"], 2),
            round(look["mains_hz"], 2), sess["length_units"], round(truth["mocap_to_host_s"], 4),
            "" if found is None else round(found, 4),
            "" if err_ms is None else round(err_ms, 1),
            "" if found is None else f"{got.get('method', '?')}, {got.get('confidence', 0):.2f}",
            f"{frames.get('valid', '?')}/{frames.get('total', '?')}",
        ])
    return rows


def write_demo_report(out: Path, summary: dict, *, live: pd.DataFrame, video: Path,
                      predictions: dict[str, pd.DataFrame] | None = None):
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    doc = Document("tipsense demo report")

    cfg = summary["study"]
    doc.paragraph(
        "Everything below was produced by `tipsense demo` on the digital twin of the HSA finger rig: "
        f"{cfg['trajectories']} simulated takes of {cfg['seconds']:g} s, two in-finger cameras at "
        f"{cfg['size'][0]}x{cfg['size'][1]} and 30 fps, OptiTrack-style mocap at 60 Hz, base marker on. "
        "The model is trained on some trajectories and judged on whole trajectories it never saw."
    )
    doc.heading("Rig and study")
    doc.paragraph(
        "Each take is one session folder as a real rig writes it (cam0.mp4, cam1.mp4, a Motive CSV "
        "export, servo.csv, session.json). The simulator also keeps its ground truth in truth/, "
        "which `prepare` never reads; here it lets us check the flash synchronisation."
    )
    doc.table(["take", "build", "wear", "room light", "mains (Hz)", "mocap units", "true offset (s)",
               "recovered (s)", "sync error (ms)", "sync method, confidence", "valid frames"], _study_rows(out, summary["prepare"]))
    fr = summary["prepare"].get("frames", {})
    if fr:
        reasons = ", ".join(f"{n} {why}" for why, n in fr.get("invalid", {}).items())
        doc.paragraph(f"`prepare` kept {fr.get('valid')} of {fr.get('total')} camera frames as labelled samples "
                      f"(dropped: {reasons}; `outside` = before the mocap started or after it stopped).")
    doc.image(_sample_frames(out / "study", plots / "sample_frames.png").relative_to(out),
              "Sample frames: several takes (build, lighting, wear), both cameras, mid-take")

    doc.heading("Accuracy on unseen trajectories (test split)")
    networks = summary.get("networks", {"SimpleCNN": summary["metrics"]})
    baselines = summary["baselines"]
    doc.table(["model", "MSE x (mm²)", "MSE y", "MSE z", "Euclidean MSE", "mean error (mm)", "median", "p95",
               "orientation (deg)"], _error_rows(networks, baselines))
    if "TipNet" in networks and "SimpleCNN" in networks:
        t, c = networks["TipNet"]["mse_sum_mm2"], networks["SimpleCNN"]["mse_sum_mm2"]
        line = f"TipNet's Euclidean MSE is {t / max(c, 1e-12):.2f}x SimpleCNN's"
        if "servo-history" in baselines:
            line += f" and {t / max(baselines['servo-history']['mse_sum_mm2'], 1e-12):.2f}x the servo-history baseline's"
        doc.paragraph(line + " (the bar a camera must clear: the servo angle's recent history, no image).")
    by_cond = networks.get("TipNet", {}).get("by_condition")
    if by_cond:
        rows = [[cond] + [networks[n].get("by_condition", {}).get(cond, {}).get("mse_sum_mm2", "") for n in networks]
                + [baselines[b].get("by_condition", {}).get(cond, {}).get("mse_sum_mm2", "") for b in baselines]
                for cond in sorted(by_cond)]
        doc.paragraph("Euclidean MSE (mm²) by recording condition:")
        doc.table(["condition", *networks, *(f"baseline {b}" for b in baselines)], rows)
    if predictions:
        doc.image(_bend_plot(predictions, plots / "error_vs_bend.png").relative_to(out), "Error against bend, both networks")
    for folder in ("run", "run_simplecnn"):
        for png in sorted((out / folder / "plots").glob("*.png")):
            doc.image(png.relative_to(out), f"{folder}: {png.stem.replace('_', ' ')}")

    doc.heading("Live estimator")
    lv = summary["live"]
    doc.paragraph(
        f"`tipsense run` with the exported TipNet ONNX model over trajectory {lv['trajectory']} (both cameras and "
        f"the servo log): "
        f"{lv.get('frames', '?')} frames, {lv.get('dropped', 0)} dropped, mean error against the "
        f"simulator's truth {lv['euclid_mm_mean']:.2f} mm (p95 {lv['euclid_mm_p95']:.2f} mm) after the sync flash."
    )
    doc.image(_live_plot(live, plots / "live_tracking.png").relative_to(out), "Live estimate vs truth")
    doc.image(video.relative_to(out), "Annotated video: camera frame beside true (solid) and predicted (dashed) position")

    doc.heading("Latency per stage (one frame at a time)")
    rows = []
    for r in summary["bench"]["results"]:
        p = r["p50_ms"]
        rows.append([r["model"], r["backend"], r["threads"], p["decode"], p["preprocess"], p["inference"], p["total"], r["fps"]])
    doc.table(["model", "backend", "threads", "decode ms", "preprocess ms", "inference ms", "total ms", "frames/s"], rows)

    doc.heading("Time taken")
    doc.table(["stage", "seconds"], [[k, round(v, 1)] for k, v in summary["timings_s"].items()])
    doc.paragraph("Rerun with a bigger study: `tipsense demo --out DIR --trajectories 20 --seconds 30`.")
    return doc.write(out)
