"""The real-time API: load a model once, hand it decoded camera frames, get tip positions in mm.

    with TipEstimator.load("runs/r1") as est:          # or "finger.onnx"
        e = est.estimate(frame)                        # uint8 HxWx3 RGB, any size
        print(e.x, e.y, e.z, e.latency_ms)

A frame is resized with ``tipsense.preprocess.resize_frame`` to the model's input size and scaled
with ``to_unit_float`` + ``normalize`` from the model's own metadata — the functions the dataset
cache and training use — so the estimator's output equals evaluation's on the same frames.
Backends: ``torch`` (default for a model folder) and ``onnxruntime`` (default for ``.onnx``; from
a model folder the graph is exported in memory, exactly as ``tipsense export`` writes it).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, TipsenseError
from .postprocess import Chain
from .preprocess import check_frame, normalize, resize_frame, to_unit_float

BACKENDS = ("torch", "onnxruntime")

# Frames may arrive read-only (memory-mapped caches, decoder buffers); to_unit_float only reads them (permute + float copy), so torch's
# warning about non-writable arrays does not apply.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


@dataclass(frozen=True)
class Estimate:
    """One frame's tip position (mm, frame B) and what it cost (ms, wall clock)."""

    x: float
    y: float
    z: float
    latency_ms: float  # the whole estimate() call: check, resize, normalise, network, post-processing
    preprocess_ms: float = math.nan
    inference_ms: float = math.nan

    @property
    def xyz(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


class _TorchBackend:
    name = "torch"

    def __init__(self, model, meta: dict[str, Any], device: str):
        import torch

        self.torch = torch
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        norm = meta.get("normalization") or {}
        self.mean, self.std = norm.get("mean"), norm.get("std")
        targets = meta["targets"]
        n = len(targets["names"])
        self.t_mean = torch.tensor(targets.get("mean") or [0.0] * n, dtype=torch.float32, device=self.device)
        self.t_std = torch.tensor(targets.get("std") or [1.0] * n, dtype=torch.float32, device=self.device)

    def prepare(self, images: np.ndarray):
        # uint8 to the device first: a quarter of the bytes of float32 cross to a GPU.
        x = to_unit_float(self.torch.as_tensor(images).to(self.device))
        return normalize(x, self.mean, self.std)

    def infer(self, x) -> np.ndarray:
        with self.torch.inference_mode():
            out = self.model(x) * self.t_std + self.t_mean
        return out.cpu().numpy().astype(np.float64)

    def close(self) -> None:
        self.model = None


class _OrtBackend:
    name = "onnxruntime"

    def __init__(self, model: bytes | str, threads: int | None, device: str):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.inter_op_num_threads = 1
        if threads:
            opts.intra_op_num_threads = int(threads)
        providers = ["CPUExecutionProvider"]
        if device.startswith("cuda"):
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise TipsenseError("onnxruntime here has no CUDAExecutionProvider; use --device cpu")
            providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
        try:
            self.session = ort.InferenceSession(model, sess_options=opts, providers=providers)
        except Exception as e:  # ORT raises its own Fail/InvalidGraph types
            where = model if isinstance(model, str) else None
            raise InputError(where, f"onnxruntime cannot load the model: {e}") from None
        self.input_name = self.session.get_inputs()[0].name
        self.batch = self.session.get_inputs()[0].shape[0]

    def prepare(self, images: np.ndarray) -> np.ndarray:
        # The graph holds /255 and the normalisation; the host only transposes HWC -> CHW.
        return np.ascontiguousarray(images.transpose(0, 3, 1, 2), dtype=np.float32)

    def infer(self, x: np.ndarray) -> np.ndarray:
        if self.batch == 1 and len(x) != 1:  # exported with a static batch of one
            return np.concatenate([self.infer(x[i : i + 1]) for i in range(len(x))])
        return self.session.run(None, {self.input_name: x})[0].astype(np.float64)

    def close(self) -> None:
        self.session = None


class TipEstimator:
    """Frames in, tip positions out. Build with :meth:`load`; use as a context manager or call close()."""

    def __init__(self, backend, meta: dict[str, Any], *, source: Path, postprocess: Iterable[Callable] = ()):
        self._backend = backend
        self.meta = meta
        self.source = source
        self.postprocess = postprocess if isinstance(postprocess, Chain) else Chain(postprocess)
        inp = meta["input"]
        self.input_size = (int(inp["width"]), int(inp["height"]))
        self.camera = inp.get("camera", "cam0")
        self.names = list(meta["targets"]["names"])

    @property
    def backend(self) -> str:
        return self._backend.name

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        backend: str | None = None,
        threads: int | None = None,
        device: str = "cpu",
        postprocess: Iterable[Callable] = (),
    ) -> TipEstimator:
        """Load a model folder (``model.json`` + ``model.safetensors``) or an exported ``.onnx``.

        ``threads`` sets the intra-op thread count (for torch this is process-wide, as torch has
        one pool). ``postprocess`` is a sequence of ``step(xyz_mm, t_s) -> xyz_mm`` callables,
        e.g. ``[OneEuroFilter()]``, applied by :meth:`estimate`.
        """
        path = Path(path)
        if backend is not None and backend not in BACKENDS:
            raise TipsenseError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        if threads is not None and threads < 1:
            raise TipsenseError(f"threads must be at least 1, got {threads}")
        if not path.exists():
            raise InputError(path, "no such model folder or ONNX file")
        if path.is_file():
            if path.suffix.lower() != ".onnx":
                raise InputError(path, "a model is a folder (model.json + model.safetensors) or an .onnx file")
            if backend not in (None, "onnxruntime"):
                raise TipsenseError(f"{path}: an ONNX file runs on the onnxruntime backend, not {backend!r}")
            from .export import read_onnx_meta

            meta = read_onnx_meta(path)
            impl = _OrtBackend(str(path), threads, device)
            return cls(impl, meta, source=path, postprocess=postprocess)

        from .models import load_model

        model, meta = load_model(path)
        if backend == "onnxruntime":
            from .export import onnx_bytes

            impl = _OrtBackend(onnx_bytes(model, meta), threads, device)
        else:
            if threads is not None:
                import torch

                torch.set_num_threads(int(threads))
            impl = _TorchBackend(model, meta, device)
        return cls(impl, meta, source=path, postprocess=postprocess)

    def _check_open(self) -> None:
        if self._backend is None:
            raise TipsenseError("this TipEstimator is closed")

    def _resize(self, frame: np.ndarray, index: int | None = None) -> np.ndarray:
        check_frame(frame, index=index)
        return resize_frame(frame, self.input_size)

    def estimate(self, frame: np.ndarray, t: float | None = None) -> Estimate:
        """Tip position for one decoded uint8 HxWx3 RGB frame of any size.

        ``t`` (s) is the frame's capture time, used by temporal filters; wall-clock time if omitted.
        """
        self._check_open()
        t0 = time.perf_counter()
        x = self._backend.prepare(self._resize(frame)[None])
        t1 = time.perf_counter()
        xyz = self._backend.infer(x)[0]
        t2 = time.perf_counter()
        if len(self.postprocess):
            xyz = np.asarray(self.postprocess(xyz, time.monotonic() if t is None else float(t)), dtype=np.float64)
        t3 = time.perf_counter()
        return Estimate(
            float(xyz[0]),
            float(xyz[1]),
            float(xyz[2]),
            latency_ms=(t3 - t0) * 1e3,
            preprocess_ms=(t1 - t0) * 1e3,
            inference_ms=(t2 - t1) * 1e3,
        )

    def estimate_batch(self, frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
        """(N, 3) positions in mm for N frames (a list, or a uint8 NxHxWx3 array); no post-processing,
        as temporal filters belong to one live stream."""
        self._check_open()
        if isinstance(frames, np.ndarray) and frames.ndim == 4:
            frames = list(frames)
        resized = [self._resize(f, i) for i, f in enumerate(frames)]
        if not resized:
            return np.zeros((0, len(self.names)))
        return self._backend.infer(self._backend.prepare(np.stack(resized)))

    def close(self) -> None:
        if self._backend is not None:
            self._backend.close()
            self._backend = None

    def __enter__(self) -> TipEstimator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
