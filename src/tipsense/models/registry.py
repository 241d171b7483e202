"""The seed's networks (SimpleCNN, SimpleCNN5, SimpleCNNMini) in one registry, and the model folder
format: weights in ``model.safetensors``, everything else in ``model.json`` — nothing is pickled.

Widths are fixed and documented here so results stay comparable across runs:

=============  ===================================================  ==========
name           layers (input 3x224x224)                             parameters
=============  ===================================================  ==========
simplecnn      [Conv-BN-ReLU-MaxPool] x3 (16, 32, 64 ch) -> FC 128 -> FC out   ~1.6 M
simplecnn5     [Conv-BN-ReLU-MaxPool] x4 (16, 32, 64, 64) -> FC 128 -> FC out  ~0.46 M
simplecnnmini  [Conv-BN-ReLU-MaxPool] x4 (16, 32, 64, 64) -> FC out             ~0.07 M
=============  ===================================================  ==========

The first convolution is 5x5 with stride 2 (the others 3x3, stride 1): it halves the cost of the
network on a CPU or a Jetson while keeping the seed's symbolic structure, and the 224x224 input.
Each MaxPool halves the map, so the FC layers still see where things are in the image — the pixel
position of the base and its marker is the answer.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from .errors import InputError
from .fsutil import read_json

MODEL_SCHEMA = "tipsense.model/1"


def _block(c_in: int, c_out: int, *, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.MaxPool2d(2),
    )


class _ConvRegressor(nn.Module):
    def __init__(self, widths: list[int], hidden: int | None, outputs: int, input_size: tuple[int, int]):
        super().__init__()
        blocks, c_in = [], 3
        for i, w in enumerate(widths):
            blocks.append(_block(c_in, w, kernel=5 if i == 0 else 3, stride=2 if i == 0 else 1))
            c_in = w
        self.features = nn.Sequential(*blocks)
        width, height = input_size
        with torch.no_grad():
            n_flat = self.features(torch.zeros(1, 3, height, width)).numel()
        if hidden is None:
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, outputs))
        else:
            self.head = nn.Sequential(
                nn.Flatten(), nn.Linear(n_flat, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, outputs)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class SimpleCNN(_ConvRegressor):
    def __init__(self, outputs: int = 3, input_size: tuple[int, int] = (224, 224)):
        super().__init__([16, 32, 64], 128, outputs, input_size)


class SimpleCNN5(_ConvRegressor):
    def __init__(self, outputs: int = 3, input_size: tuple[int, int] = (224, 224)):
        super().__init__([16, 32, 64, 64], 128, outputs, input_size)


class SimpleCNNMini(_ConvRegressor):
    def __init__(self, outputs: int = 3, input_size: tuple[int, int] = (224, 224)):
        super().__init__([16, 32, 64, 64], None, outputs, input_size)


MODELS: dict[str, type[nn.Module]] = {
    "simplecnn": SimpleCNN,
    "simplecnn5": SimpleCNN5,
    "simplecnnmini": SimpleCNNMini,
}


def build_model(name: str, *, outputs: int = 3, input_size: tuple[int, int] = (224, 224)) -> nn.Module:
    key = name.lower()
    if key not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(MODELS)}")
    return MODELS[key](outputs=outputs, input_size=tuple(input_size))


def save_model(run_dir: str | Path, model: nn.Module, meta: dict[str, Any]) -> None:
    """Write ``model.safetensors`` + ``model.json`` into ``run_dir`` (which must exist).

    ``meta`` must hold at least::

        {"architecture": "simplecnn",
         "input": {"width": 224, "height": 224, "camera": "cam0"},
         "normalization": {"mean": [r, g, b] | null, "std": [r, g, b] | null},   # on pixels / 255
         "targets": {"names": ["x", "y", "z"], "units": "mm", "mean": [...], "std": [...]}}

    and usually also ``config``, ``command`` and ``dataset`` (path + fingerprint). The network's
    raw output o maps to millimetres as ``o * targets.std + targets.mean``.
    """
    run_dir = Path(run_dir)
    for key in ("architecture", "input", "normalization", "targets"):
        if key not in meta:
            raise ValueError(f"model metadata needs {key!r}")
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(run_dir / "model.safetensors"))
    (run_dir / "model.json").write_text(json.dumps({"schema": MODEL_SCHEMA, **meta}, indent=2) + "\n")


def read_model_meta(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / "model.json"
    meta = read_json(path, missing="a model folder needs model.json and model.safetensors")
    if meta.get("schema") != MODEL_SCHEMA:
        raise InputError(path, f"schema is {meta.get('schema')!r}, expected {MODEL_SCHEMA!r}")
    for key in ("architecture", "input", "normalization", "targets"):
        if key not in meta:
            raise InputError(path, f"missing key {key!r}")
    return meta


def load_model(run_dir: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Load a model folder (no unpickling) and return ``(model in eval mode, meta)``."""
    run_dir = Path(run_dir)
    meta = read_model_meta(run_dir)
    weights = run_dir / "model.safetensors"
    if not weights.is_file():
        raise InputError(weights, "missing: a model folder needs model.json and model.safetensors")
    inp = meta["input"]
    try:
        model = build_model(
            meta["architecture"], outputs=len(meta["targets"]["names"]), input_size=(inp["width"], inp["height"])
        )
    except ValueError as e:
        raise InputError(run_dir / "model.json", str(e)) from None
    try:
        state = load_file(str(weights))
        model.load_state_dict(state, strict=True)
    except (RuntimeError, OSError, Exception) as e:  # safetensors raises its own error types
        raise InputError(weights, f"weights do not match architecture {meta['architecture']!r}: {e}") from None
    model.eval()
    return model, meta
