"""Latency of the whole live path, one frame at a time: decode from H.264, resize + normalise,
inference, total — the first call separately, then p50 / p95 over many frames — for each model,
backend, device and thread count, with a description of the machine.

The clip is a short simulated 480x360 recording (the seed's camera), encoded once with libx264,
so decode costs what it costs on the robot's own files. Without a model run, the seed
architectures get fixed-seed random weights (latency does not depend on the weights) and
normalisation statistics measured on the clip.
"""

from __future__ import annotations

import contextlib
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .estimator import BACKENDS, TipEstimator
from .preprocess import RESIZE_NAME

CLIP_SIZE = (480, 360)
CLIP_SECONDS = 2.0


def machine() -> dict[str, Any]:
    """CPU model, usable threads, library versions, GPU if any."""
    import av
    import onnx
    import onnxruntime
    import PIL
    import torch

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    info = {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "threads_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "onnxruntime_providers": onnxruntime.get_available_providers(),
        "onnx": onnx.__version__,
        "av": av.__version__,
        "numpy": np.__version__,
        "pillow": PIL.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    return info


def make_clip(path: Path, *, seconds: float = CLIP_SECONDS, size: tuple[int, int] = CLIP_SIZE) -> tuple[Path, str]:
    """Encode a short simulated clip at ``size`` (the rig's cam0 view); returns (path, kind)."""
    try:
        from .sim.study import simulate_study
    except ImportError:  # the simulator is optional for timing; a moving-blob clip decodes alike
        return _synthetic_clip(path, seconds=seconds, size=size), "synthetic"
    sessions = simulate_study(path, trajectories=1, seconds=seconds, size=size, progress=False)
    return Path(sessions[0]) / "cam0.mp4", "simulated"


def _synthetic_clip(folder: Path, *, seconds: float, size: tuple[int, int], fps: int = 30) -> Path:
    import av

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "cam0.mp4"
    w, h = size
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        for i in range(int(seconds * fps)):
            cx, cy = w / 2 + 60 * np.sin(i / 9), h / 2 + 40 * np.cos(i / 7)
            blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 800.0)
            img = (30 + 180 * blob[..., None] + rng.normal(0, 4, (h, w, 1))).clip(0, 255).astype(np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(np.repeat(img, 3, axis=2), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


class _Clip:
    """Decodes the clip one frame at a time, forever (it reopens at the end), timing each decode."""

    def __init__(self, path: Path, threads: int):
        self.path, self.threads = path, threads
        self._open()

    def _open(self) -> None:
        import av

        self.container = av.open(str(self.path))
        stream = self.container.streams.video[0]
        stream.codec_context.thread_count = self.threads
        self.it = self.container.decode(stream)

    def next(self) -> tuple[np.ndarray, float]:
        import av

        from .errors import InputError

        t0 = time.perf_counter()
        try:
            try:
                frame = next(self.it)
            except StopIteration:
                self.container.close()
                self._open()
                t0 = time.perf_counter()  # reopening the file is not decode cost
                frame = next(self.it)
        except av.error.FFmpegError as e:  # damage past the first frame (which _check_clip decoded)
            raise InputError(self.path, f"decoding failed: {getattr(e, 'strerror', None) or e}") from None
        image = frame.to_ndarray(format="rgb24")
        return image, (time.perf_counter() - t0) * 1e3

    def close(self) -> None:
        self.container.close()


def _check_clip(clip: Path) -> dict[str, Any]:
    """Size and codec of ``clip``, after decoding it once through: an empty, truncated or damaged
    file is an InputError naming it (from the video reader), before any model is built, rather
    than a benchmark that silently loops over the part that decodes."""
    from .io.video import open_video

    with open_video(clip) as v:
        info = {"width": v.width, "height": v.height, "codec": v.codec}
        v.timestamps()
    return info


def _random_model(name: str, folder: Path, clip: Path) -> Path:
    """A model folder with fixed-seed random weights and the clip's own normalisation statistics."""
    import torch

    from .io.video import open_video
    from .models import build_model, save_model
    from .preprocess import resize_frame, to_unit_float

    with open_video(clip) as v:
        imgs = [resize_frame(img, (224, 224)) for _, (_, _, img) in zip(range(30), v.frames())]
    x = to_unit_float(np.stack(imgs))
    torch.manual_seed(0)
    model = build_model(name)
    run = folder / name
    run.mkdir(parents=True, exist_ok=True)
    meta = {
        "architecture": name,
        "input": {"width": 224, "height": 224, "camera": "cam0", "resize": RESIZE_NAME},
        "normalization": {"mean": x.mean((0, 2, 3)).tolist(), "std": x.std((0, 2, 3)).tolist()},
        "targets": {"names": ["x", "y", "z"], "units": "mm", "mean": [0.0, 0.0, 100.0], "std": [10.0, 10.0, 5.0]},
        "config": {"note": "random weights for benchmarking"},
    }
    save_model(run, model, meta)
    return run


def _stats(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 4)


def bench_one(path: Path, clip: Path, *, backend: str, threads: int, device: str, n_frames: int) -> dict[str, Any]:
    """One configuration: first call, then ``n_frames`` frames decoded and estimated one by one."""
    est = TipEstimator.load(path, backend=backend, threads=threads, device=device)
    src = _Clip(clip, threads)
    try:
        image, dec = src.next()
        e = est.estimate(image)
        first = {
            "decode": round(dec, 4),
            "preprocess": round(e.preprocess_ms, 4),
            "inference": round(e.inference_ms, 4),
            "total": round(dec + e.latency_ms, 4),
        }
        stages: dict[str, list[float]] = {"decode": [], "preprocess": [], "inference": [], "estimate": [], "total": []}
        for _ in range(n_frames):
            image, dec = src.next()
            e = est.estimate(image)
            stages["decode"].append(dec)
            stages["preprocess"].append(e.preprocess_ms)
            stages["inference"].append(e.inference_ms)
            stages["estimate"].append(e.latency_ms)  # decoded frame in, position out
            stages["total"].append(dec + e.latency_ms)
    finally:
        src.close()
        est.close()
    mean_total = float(np.mean(stages["total"]))
    return {
        "backend": backend,
        "device": device,
        "threads": threads,
        "first_call_ms": first,
        "p50_ms": {k: _stats(v, 50) for k, v in stages.items()},
        "p95_ms": {k: _stats(v, 95) for k, v in stages.items()},
        "fps": round(1000.0 / mean_total, 2),
        "frames": n_frames,
    }


def _ratio(results: list[dict], model: str, stage: str) -> float | None:
    pick = {
        r["backend"]: r["p50_ms"][stage]
        for r in results
        if r["model"] == model and r["threads"] == 1 and r["device"] == "cpu"
    }
    if "torch" in pick and "onnxruntime" in pick and pick["onnxruntime"] > 0:
        return round(pick["torch"] / pick["onnxruntime"], 3)
    return None


def run_bench(
    *,
    models: list[str] | None = None,
    backends: list[str] | None = None,
    threads: list[int] | None = None,
    n_frames: int = 200,
    devices: list[str] | None = None,
    progress: bool = True,
    clip: Path | None = None,
) -> dict[str, Any]:
    """The ``bench --json`` object: ``{"results": [...], "machine": {...}, "ratios": {...}}``.

    ``models``: architecture names (random weights) or model folders / .onnx files (default: the
    three seed architectures). ``threads``: default 1..usable cores. ``devices``: default cpu, plus
    cuda when torch sees a GPU.
    """
    import torch

    from .errors import InputError, TipsenseError
    from .models import MODELS

    models = models or list(MODELS)
    backends = backends or list(BACKENDS)
    for b in backends:
        if b not in BACKENDS:
            raise TipsenseError(f"unknown backend {b!r}; choose one of {', '.join(BACKENDS)}")
    n_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = threads or list(range(1, n_cores + 1))
    devices = devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    torch_threads = torch.get_num_threads()

    with tempfile.TemporaryDirectory(prefix="tipsense-bench-") as tmp:
        tmp = Path(tmp)
        clip_kind = "given"
        if clip is None:
            clip, clip_kind = make_clip(tmp / "clip")
        else:
            clip = Path(clip)
            if not clip.is_file():
                raise InputError(clip, "no such video file to benchmark decoding on")
        clip_info = {"kind": clip_kind, **_check_clip(clip)}
        paths = {}
        for m in models:
            if m.lower() in MODELS and not Path(m).exists():
                paths[m.lower()] = _random_model(m.lower(), tmp / "models", clip)
            elif Path(m).exists():
                paths[Path(m).name] = Path(m)
            else:
                raise TipsenseError(f"{m!r}: neither an architecture ({', '.join(MODELS)}) nor a model folder / .onnx file")
        configs = []
        for name, path in paths.items():
            for device in devices:
                for b in backends:
                    if path.suffix.lower() == ".onnx" and b != "onnxruntime":
                        continue  # an exported file has no torch weights
                    for k in [1] if device == "cuda" else threads:
                        configs.append((name, path, b, k, device))
        results = []
        prog = None
        if progress:
            from rich.progress import Progress

            prog = Progress(transient=True)
            prog.start()
            task = prog.add_task("bench", total=len(configs))
        try:
            for name, path, b, k, device in configs:
                if prog:
                    prog.update(task, description=f"{name} {b} {device} {k}t")
                try:
                    r = bench_one(path, clip, backend=b, threads=k, device=device, n_frames=n_frames)
                except TipsenseError as e:
                    if device == "cpu":
                        raise
                    r = {"backend": b, "device": device, "threads": k, "skipped": str(e)}
                results.append({"model": name, **r})
                if prog:
                    prog.advance(task)
        finally:
            if prog:
                prog.stop()
            torch.set_num_threads(torch_threads)
    done = [r for r in results if "p50_ms" in r]
    ratios = {}
    for name in paths:
        ratios[name] = {
            "torch_over_onnxruntime_1thread": {
                s: _ratio(done, name, s) for s in ("inference", "preprocess", "estimate", "total")
            }
        }
    return {
        "results": results,
        "machine": machine(),
        "clip": clip_info,
        "ratios": ratios,
    }


def format_table(result: dict[str, Any]) -> list[str]:
    """Human-readable lines: one row per configuration, milliseconds."""
    m = result["machine"]
    lines = [
        f"machine: {m['cpu']} ({m['threads_usable']} usable threads); torch {m['torch']}, "
        f"onnxruntime {m['onnxruntime']}, av {m['av']}; cuda: {m['cuda']}",
        f"{'model':<14} {'backend':<12} {'dev':<4} {'thr':>3} | {'first':>7} | p50 {'decode':>7} {'prep':>6} "
        f"{'infer':>6} {'total':>6} | p95 {'total':>6} | {'fps':>6}",
    ]
    for r in result["results"]:
        if "p50_ms" not in r:
            lines.append(f"{r['model']:<14} {r['backend']:<12} {r['device']:<4} {r['threads']:>3} | skipped: {r['skipped']}")
            continue
        p, q = r["p50_ms"], r["p95_ms"]
        lines.append(
            f"{r['model']:<14} {r['backend']:<12} {r['device']:<4} {r['threads']:>3} | {r['first_call_ms']['total']:7.2f} | "
            f"    {p['decode']:7.2f} {p['preprocess']:6.2f} {p['inference']:6.2f} {p['total']:6.2f} |     {q['total']:6.2f} | {r['fps']:6.1f}"
        )
    for name, rat in result.get("ratios", {}).items():
        r = rat["torch_over_onnxruntime_1thread"]
        lines.append(f"{name}: torch / onnxruntime at 1 thread (p50): " + ", ".join(f"{k} {v}x" for k, v in r.items()))
    return lines


def compare_backends(path: Path, clip: Path, *, n_frames: int = 300, threads: int = 1) -> dict[str, Any]:
    """Torch eager vs ONNX Runtime on literally the same frames: each frame is decoded once and
    handed to both estimators in turn (alternating which goes first), so load changes on a shared
    machine hit both alike. Returns p50/p95 per stage per backend and the torch/ORT ratios."""
    ests = {b: TipEstimator.load(path, backend=b, threads=threads) for b in BACKENDS}
    src = _Clip(clip, threads)
    stages = {b: {"decode": [], "preprocess": [], "inference": [], "estimate": [], "total": []} for b in BACKENDS}
    try:
        image, _ = src.next()
        first = {b: round(e.estimate(image).latency_ms, 4) for b, e in ests.items()}
        for i in range(n_frames):
            image, dec = src.next()
            for b in BACKENDS if i % 2 == 0 else BACKENDS[::-1]:
                e = ests[b].estimate(image)
                s = stages[b]
                s["decode"].append(dec)
                s["preprocess"].append(e.preprocess_ms)
                s["inference"].append(e.inference_ms)
                s["estimate"].append(e.latency_ms)
                s["total"].append(dec + e.latency_ms)
    finally:
        src.close()
        for e in ests.values():
            e.close()
    out: dict[str, Any] = {"threads": threads, "frames": n_frames, "first_call_ms": first}
    for b in BACKENDS:
        out[b] = {
            "p50_ms": {k: _stats(v, 50) for k, v in stages[b].items()},
            "p95_ms": {k: _stats(v, 95) for k, v in stages[b].items()},
            "fps": round(1000.0 / float(np.mean(stages[b]["total"])), 2),
        }
    out["ratio"] = {
        k: round(out["torch"]["p50_ms"][k] / out["onnxruntime"]["p50_ms"][k], 3)
        for k in ("preprocess", "inference", "estimate", "total")
    }
    return out
