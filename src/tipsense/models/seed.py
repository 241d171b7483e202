"""The seed's three networks, unchanged: SimpleCNN, SimpleCNN5 and SimpleCNNMini.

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

import torch
from torch import nn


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


