"""The one image preprocessing path shared by dataset building, training and the live estimator.

A frame goes: camera uint8 HxWx3 -> ``resize_frame`` (antialiased, done once when the dataset
cache is built, and per frame in the estimator) -> ``to_unit_float`` (NCHW float in [0, 1]) ->
augmentation (training only) -> ``normalize`` with the training split's per-channel statistics.
Keeping these in one module is what makes the estimator's output equal evaluation's.
"""

from __future__ import annotations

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
