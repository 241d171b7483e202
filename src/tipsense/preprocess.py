"""The one image preprocessing path shared by dataset building, training and the live estimator.

A frame goes: camera uint8 HxWx3 -> ``resize_frame`` (antialiased, done once when the dataset
cache is built, and per frame in the estimator) -> ``to_unit_float`` (NCHW float in [0, 1]) ->
augmentation (training only) -> ``normalize`` with the training split's per-channel statistics.
Keeping these in one module is what makes the estimator's output equal evaluation's.
"""

from __future__ import annotations

import av
import numpy as np
import torch
import torch.nn.functional as F

from .errors import InputError

# Bilinear with antialias=True widens the filter's support when shrinking (PIL's definition of a
# bilinear resize; the two agree to +-1 grey level on ~0.1 % of pixels), so fine texture does not
# alias. On uint8 input torch runs a vectorised kernel: about 0.3 ms for 480x360 -> 224x224 on
# one core, a sixth of PIL's time, which matters on the live path and in dataset building alike.
RESIZE_NAME = "torch-bilinear-antialias"


def check_frame(frame: np.ndarray, *, where: str | None = None, index: int | None = None) -> None:
    """Raise InputError unless ``frame`` is a uint8 HxWx3 array (RGB, as decoded from the camera)."""
    if not isinstance(frame, np.ndarray):
        raise InputError(where, f"a frame must be a numpy array, got {type(frame).__name__}", frame=index)
    if frame.dtype != np.uint8:
        raise InputError(where, f"a frame must be uint8, got {frame.dtype}", frame=index)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise InputError(where, f"a frame must be HxWx3 (RGB), got shape {frame.shape}", frame=index)


def resize_frame(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a uint8 HxWx3 frame to ``size`` = (width, height); returns uint8 HxWx3."""
    width, height = size
    if frame.shape[1] == width and frame.shape[0] == height:
        return np.ascontiguousarray(frame)
    # HWC viewed as a 1x3xHxW tensor in channels-last memory: no copy, and the fast uint8 path.
    chw = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1).unsqueeze(0)
    with torch.inference_mode():
        out = F.interpolate(chw, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return np.ascontiguousarray(out[0].permute(1, 2, 0).numpy())


def to_unit_float(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 NHWC (or one HWC frame) -> float32 NCHW in [0, 1]."""
    t = torch.as_tensor(images)
    if t.ndim == 3:
        t = t.unsqueeze(0)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def normalize(x: torch.Tensor, mean: list[float] | None, std: list[float] | None) -> torch.Tensor:
    """Per-channel standardisation; ``None`` statistics mean the model was trained without it."""
    if mean is None or std is None:
        return x
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, -1, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, -1, 1, 1)
    return (x - m) / s


# ------------------------------------------------------------------------------ TipNet's input
# TipNet reads grey: the luma plane the camera's H.264 stream already carries, reduced by an integer
# factor with an area filter. FFmpeg's swscale does both in one SIMD pass straight from the
# decoder's YUV frame (0.08-0.12 ms for 480x360 -> 120x90 on one core, against 0.3 ms for the
# antialiased colour resize to 224x224). A numpy frame goes through the same swscale path (RGB is
# converted to luma there first, which costs more: hand the estimator the decoder's frames).
LUMA_NAME = "swscale-area-gray"
LUMA_FACTOR = 4


def luma_size(width: int, height: int, factor: int = LUMA_FACTOR) -> tuple[int, int]:
    """(width, height) of TipNet's input for a source of ``width`` x ``height``."""
    return max(1, width // factor), max(1, height // factor)


def luma_small(frame, size: tuple[int, int]) -> np.ndarray:
    """A decoded frame (``av.VideoFrame``, uint8 HxW grey or HxWx3 RGB) -> uint8 (height, width) luma."""
    width, height = size
    if isinstance(frame, np.ndarray):
        if frame.dtype != np.uint8 or frame.ndim not in (2, 3) or (frame.ndim == 3 and frame.shape[2] != 3):
            raise InputError(None, f"a frame must be uint8 HxW (grey) or HxWx3 (RGB), got {frame.dtype} {frame.shape}")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="gray" if frame.ndim == 2 else "rgb24")
    return frame.reformat(width=width, height=height, format="gray", interpolation="AREA").to_ndarray()
