"""The real-time API: load a model once, hand it decoded camera frames, get the tip pose.

    with TipEstimator.load("runs/tipnet") as est:                 # or "finger.onnx"
        e = est.estimate((frame_cam0, frame_cam1), servo_deg=41.5)
        print(e.x, e.y, e.z, e.quat, e.latency_ms)
        est.reset()                                               # a new stream: clear the state

TipNet (the default, a sequence model) reads one frame per camera it was trained with, plus the
servo angle when it used one (a model trained on the servo angle's recent past gets its features
from the angles and the times ``t`` of the calls: pass the frames' capture times), and keeps its
recent-past state between calls. A frame is the
decoder's ``av.VideoFrame`` (fast path: its luma plane is box-reduced in place, no RGB
conversion, exactly as ``prepare`` built the training cache) or a numpy uint8 array (RGB HxWx3, or
grey HxW; RGB is converted to luma first, which is slower and not bit-identical to the decoder's
luma). Position comes in mm, the orientation as a quaternion (qx, qy, qz, qw).

The seed's networks (SimpleCNN family) read one RGB frame: it is resized with
``tipsense.preprocess.resize_frame`` and scaled with ``to_unit_float`` + ``normalize`` from the
model's own metadata — the functions the dataset cache and training use — so the estimator's
output equals evaluation's on the same frames.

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

import av
import numpy as np
import torch

from ..data.preprocess import check_frame
from ..data.servo_history import ServoHistory
from ..data.validity import Validity, check_moment
from ..errors import InputError, TipsenseError
from ..models import load_model
from ..models.sequence_io import is_sequence_meta, sequence_io
from ..prepare.reduce import luma_small, resize_frame
from .backends import OrtBackend, OrtStep, TorchBackend, TorchStep
from .export import onnx_bytes, read_onnx_meta
from .postprocess import Chain, quaternion_from_matrix

BACKENDS = ("torch", "onnxruntime")

# Frames may arrive read-only (memory-mapped caches, decoder buffers); to_unit_float only reads them (permute + float copy), so torch's
# warning about non-writable arrays does not apply.
warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


@dataclass(frozen=True)
class Estimate:
    """One frame's tip pose (mm and a unit quaternion, frame B) and what it cost (ms, wall clock)."""

    x: float
    y: float
    z: float
    latency_ms: float  # the whole estimate() call: check, resize, normalise, network, post-processing
    preprocess_ms: float = math.nan
    inference_ms: float = math.nan
    # Orientation, for models that estimate it (None otherwise).
    qx: float | None = None
    qy: float | None = None
    qz: float | None = None
    qw: float | None = None
    # False when this estimate must not be trusted (an invalid frame does not update a sequence
    # model's state and the estimate coasts on the held state and the servo angle; an unfamiliar
    # one is still read up to the drop limit); ``reason`` says why: one of
    # tipsense.validity.REASONS (flash, saturated, dark, frozen, corrupt, unfamiliar, unpaired, caller).
    valid: bool = True
    reason: str | None = None
    # One standard deviation of x, y, z (mm) and of the orientation (deg), calibrated on the
    # validation split, grown while coasting and widened on an unfamiliar frame (TipNet; None for
    # the seed's networks).
    sigma_mm: tuple[float, float, float] | None = None
    sigma_deg: float | None = None
    coasting: int = 0  # frames in a row up to and including this one that the network did not read
    novelty: float | None = None  # the network's distance of this frame from its training frames

    @property
    def xyz(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    @property
    def quat(self) -> np.ndarray | None:
        """(qx, qy, qz, qw), or None for a position-only model."""
        return None if self.qw is None else np.array([self.qx, self.qy, self.qz, self.qw])


class TipEstimator:
    """Frames in, tip poses out. Build with :meth:`load`; use as a context manager or call close().

    For a sequence model (TipNet) the estimator holds the recent-past state: one instance per
    stream, :meth:`reset` between streams."""

    def __init__(self, backend, meta: dict[str, Any], *, source: Path, postprocess: Iterable[Callable] = ()):
        self._backend = backend
        self.meta = meta
        self.source = source
        self.postprocess = postprocess if isinstance(postprocess, Chain) else Chain(postprocess)
        inp = meta["input"]
        self.input_size = (int(inp["width"]), int(inp["height"]))
        self.camera = inp.get("camera", "cam0")
        self.names = list(meta["targets"]["names"])
        self.is_sequence = is_sequence_meta(meta)
        if self.is_sequence:
            io_ = sequence_io(meta)
            self.cameras: list[str] = io_["cameras"]
            self.uses_servo: bool = io_["servo"]
            self.has_orientation: bool = io_["orientation"]
            self.luma_method: str = io_["resize"]  # the reduction the model's training frames went through
            self._frames = np.zeros((1, len(self.cameras), self.input_size[1], self.input_size[0]), np.uint8)
            self._previous: np.ndarray | None = None  # the last frames, for the frozen check
            self._previous_sums: np.ndarray | None = None  # and their pixel sums
            self._state = backend.initial_state()
            self._run = 0  # invalid frames in a row
            # a model that reads the servo angle's recent past: the features, kept up to date here
            self._servo_history = ServoHistory() if io_["servo_history"] else None
            self.validity = Validity.from_meta(meta, source if source.is_file() else source / "model.json")
        else:
            self.cameras, self.uses_servo, self.has_orientation = [self.camera], False, False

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

            meta = read_onnx_meta(path)
            return cls._build(path, meta, lambda io_: OrtStep(str(path), io_, threads, device),
                              lambda: OrtBackend(str(path), threads, device), postprocess)

        model, meta = load_model(path)
        if threads is not None and backend != "onnxruntime":
            torch.set_num_threads(int(threads))
        if backend == "onnxruntime":
            graph = lambda: onnx_bytes(model, meta)  # noqa: E731
            return cls._build(path, meta, lambda io_: OrtStep(graph(), io_, threads, device),
                              lambda: OrtBackend(graph(), threads, device), postprocess)
        return cls._build(path, meta, lambda io_: TorchStep(model, io_, device),
                          lambda: TorchBackend(model, meta, device), postprocess)

    @classmethod
    def _build(cls, path: Path, meta: dict[str, Any], sequence_backend, frame_backend, postprocess) -> TipEstimator:
        if not is_sequence_meta(meta):
            return cls(frame_backend(), meta, source=path, postprocess=postprocess)
        try:
            io_ = sequence_io(meta)
        except InputError as e:  # model.json parts that disagree: name the file they came from
            raise InputError(path if path.is_file() else path / "model.json", e.message) from None
        return cls(sequence_backend(io_), meta, source=path, postprocess=postprocess)

    def _check_open(self) -> None:
        if self._backend is None:
            raise TipsenseError("this TipEstimator is closed")

    def _resize(self, frame: np.ndarray, index: int | None = None) -> np.ndarray:
        if isinstance(frame, av.VideoFrame):
            frame = frame.to_ndarray(format="rgb24")
        check_frame(frame, index=index)
        return resize_frame(frame, self.input_size)

    def _frame_list(self, frames) -> tuple:
        """One frame, or one per camera in the model's camera order, as a tuple; InputError otherwise."""
        got = tuple(frames) if isinstance(frames, (tuple, list)) else (frames,)
        if len(got) != len(self.cameras):
            raise InputError(None, f"this model reads {len(self.cameras)} camera(s) ({', '.join(self.cameras)}) "
                                   f"per estimate; got {len(got)} frame(s)")
        return got

    def estimate(self, frames, t: float | None = None, *, servo_deg: float | None = None, valid: bool = True,
                 reason: str | None = None) -> Estimate:
        """The tip pose for one moment: one decoded frame, or a tuple of one frame per camera
        (``self.cameras`` order), each an ``av.VideoFrame`` or a numpy uint8 RGB HxWx3 / grey HxW array.

        ``t`` (s) is the frames' capture time, used by temporal filters and by a model that reads
        the servo angle's recent past (its features follow the angle in time); wall-clock time if
        omitted.
        ``servo_deg``: the present servo angle, required by a model trained with it (ignored by
        others). Sequence models check every frame (tipsense.data.validity) and flag the estimate invalid,
        with a reason, where one fails; ``valid=False`` (with a ``reason``, e.g. ``unpaired``) flags it
        from outside. A frame given as None (the decoder could not read it) is ``corrupt``. An
        invalid frame does not update the state: the estimate coasts, its sigma growing; after a
        long run of them the state is reset.
        """
        self._check_open()
        if self.is_sequence:
            return self._estimate_step(self._frame_list(frames), t, servo_deg,
                                       None if valid else (reason or "caller"))
        got = self._frame_list(frames) if isinstance(frames, (tuple, list)) and len(frames) and \
            isinstance(frames[0], (np.ndarray, av.VideoFrame)) else (frames,)
        t0 = time.perf_counter()
        x = self._backend.prepare(self._resize(got[0])[None])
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

    def _luma_into(self, k: int, frame) -> None:
        """Camera ``k``'s frame -> the model's grey input, written into the reused input buffer."""
        w, h = self.input_size
        if isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.shape == (h, w):
            self._frames[0, k] = frame  # already the model's input (a frame of the dataset's luma cache)
            return
        if not isinstance(frame, (np.ndarray, av.VideoFrame)):
            raise InputError(None, f"camera {self.cameras[k]}: a frame must be an av.VideoFrame or a numpy uint8 "
                                   f"array, got {type(frame).__name__}")
        try:
            self._frames[0, k] = luma_small(frame, self.input_size, self.luma_method)
        except InputError as e:
            raise InputError(None, f"camera {self.cameras[k]}: {e.message}") from None

    def _servo_value(self, servo_deg) -> float | None:
        if not self.uses_servo:
            return None
        if servo_deg is None:
            raise InputError(None, "this model was trained with the servo angle: pass servo_deg (degrees; "
                                   "`tipsense run --servo FILE|udp://HOST:PORT`)")
        try:
            value = float(servo_deg)
        except (TypeError, ValueError):
            raise InputError(None, f"servo_deg must be a number of degrees, got {servo_deg!r}") from None
        if not math.isfinite(value):
            raise InputError(None, f"servo_deg must be finite, got {value}")
        return value

    def _estimate_step(self, frames: tuple, t: float | None, servo_deg, reason: str | None) -> Estimate:
        t0 = time.perf_counter()
        servo = self._servo_value(servo_deg)
        if self._servo_history is not None:  # updated on every frame, valid or not, as in training
            servo = self._servo_history.update(time.monotonic() if t is None else t, servo)
        got = 0
        for k, frame in enumerate(frames):
            if frame is None:
                reason = reason or "corrupt"  # the buffer keeps the last frame; the graph ignores it
                continue
            self._luma_into(k, frame)
            got += 1
        sums = None  # the frames' pixel sums, where the checks computed them
        if reason is None:
            reason, sums = check_moment(self._frames[0], None if self._previous is None else self._previous[0],
                                        self.validity.checks, previous_sums=self._previous_sums)
        if got == len(frames):  # a complete moment: the next one's frozen check compares with it
            self._previous, self._previous_sums = self._frames.copy(), sums
        t1 = time.perf_counter()
        xyz, rot, self._state, sigma, sigma_deg, novelty = self._backend.step(self._frames, servo, self._state,
                                                                              reason is None)
        t2 = time.perf_counter()
        # the graph read the frame unless it was invalid or beyond the drop limit (then it kept the state)
        read = reason is None and bool(self.validity.read_by_network(novelty))
        if reason is None and (not read or novelty > self.validity.novelty_limit):
            reason = "unfamiliar"
        self._run = 0 if read else self._run + 1
        if self._run > self.validity.coasting.max_frames:
            self._state = self._backend.initial_state()  # the held past is too old to mean anything
        scale = float(self.validity.sigma_factor(self._run, novelty, read))
        q = quaternion_from_matrix(rot) if self.has_orientation else (None, None, None, None)
        if len(self.postprocess):
            xyz = np.asarray(self.postprocess(xyz, time.monotonic() if t is None else float(t)), dtype=np.float64)
        t3 = time.perf_counter()
        return Estimate(float(xyz[0]), float(xyz[1]), float(xyz[2]), latency_ms=(t3 - t0) * 1e3,
                        preprocess_ms=(t1 - t0) * 1e3, inference_ms=(t2 - t1) * 1e3,
                        qx=q[0], qy=q[1], qz=q[2], qw=q[3], valid=reason is None, reason=reason,
                        sigma_mm=tuple(float(v) * scale for v in sigma),
                        sigma_deg=float(sigma_deg) * scale if self.has_orientation else None,
                        coasting=self._run, novelty=float(novelty))

    def reset(self) -> None:
        """Forget the past: zero a sequence model's state and reset the post-processing filters."""
        self._check_open()
        if self.is_sequence:
            self._state = self._backend.initial_state()
            self._previous, self._previous_sums, self._run = None, None, 0
            if self._servo_history is not None:
                self._servo_history.reset()
        self.postprocess.reset()

    def estimate_batch(self, frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
        """(N, 3) positions in mm for N frames (a list, or a uint8 NxHxWx3 array) of a single-frame
        model; no post-processing, as temporal filters belong to one live stream."""
        self._check_open()
        if self.is_sequence:
            raise TipsenseError(f"{self.meta['architecture']} carries state from frame to frame: call estimate() "
                                "once per frame, in time order (estimate_batch is for single-frame models)")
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
