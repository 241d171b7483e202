"""The observability benchmark's second learner: TipNet's image path (its trunk and flat map, the
frames it reads: the dataset's grey luma cache) trained frame by frame on all six pose axes at once,
for cam0, cam1 or both cameras. Untuned: the vision-first step's optimiser (Adam 1e-3, cosine decay,
batches of 32 frames, the same per-frame brightness/contrast/gamma jitter), a fixed number of epochs,
the last one scored. Where the trees on a 24x18 thumbnail's principal components see only the
picture's broad layout, this one reads it at the estimator's own resolution.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from torch import nn

from tipsense.data.sequences import open_luma_cache, read_luma_rows
from tipsense.errors import InputError
from tipsense.learn.loop import cosine_rate
from tipsense.learn.perturb import window_light_jitter
from tipsense.models.tipnet import TipNet

EPOCHS = 8
BATCH = 32
LR = 1e-3
HIDDEN = 64


def luma_frames(data, rows: np.ndarray) -> np.ndarray:
    """(N, H, W) uint8 grey frames of the given rows of the dataset's luma cache."""
    try:
        cache = open_luma_cache(data)
    except InputError as e:
        sys.exit(f"{e} (the network learner reads it; or pass --learners trees)")
    return read_luma_rows(cache, rows)


class PictureRegressor(nn.Module):
    """TipNet's image features of one or more cameras -> the standardised pose axes."""

    def __init__(self, cameras: int, size: tuple[int, int], outputs: int, pixels: np.ndarray):
        super().__init__()
        self.net = TipNet(cameras=cameras, input_size=size, servo=False, temporal="none", orientation=False,
                          fusion="single", novelty_image_stats=False)
        self.net.set_statistics(image_mean=float(pixels.mean() / 255.0), image_std=float(pixels.std() / 255.0),
                                target_mean=np.zeros(3), target_std=np.ones(3))
        self.head = nn.Sequential(nn.Linear(self.net.features, HIDDEN), nn.ReLU(inplace=True), nn.Linear(HIDDEN, outputs))

    def forward(self, x01: torch.Tensor) -> torch.Tensor:  # (N, cameras, H, W) in [0, 1]
        return self.head(self.net.image_features(x01)[:, :self.net.features])


def fit_and_predict(frames: np.ndarray, y: np.ndarray, is_train: np.ndarray, seed: int,
                    epochs: int = EPOCHS) -> np.ndarray:
    """``frames`` (N, cameras, H, W) uint8, targets ``y`` (N, axes): trained on the ``is_train``
    rows, the predictions (in target units) of the others."""
    torch.manual_seed(seed)
    mean, std = y[is_train].mean(axis=0), y[is_train].std(axis=0) + 1e-9
    target = torch.from_numpy(((y - mean) / std).astype(np.float32))
    h, w = frames.shape[-2:]
    model = PictureRegressor(frames.shape[1], (w, h), y.shape[1], frames[is_train])
    model.net.channels_last()
    optimizer = torch.optim.Adam(model.parameters(), lr=LR)
    jitter = window_light_jitter(0.2, np.random.default_rng([seed, 7]))
    train_rows = np.flatnonzero(is_train)
    as_input = lambda rows: torch.from_numpy(frames[rows]).float().div_(255.0)  # noqa: E731
    for epoch in range(epochs):
        model.train()
        for g in optimizer.param_groups:
            g["lr"] = cosine_rate(LR, epoch, epochs)
        order = np.random.default_rng([seed, 11, epoch]).permutation(train_rows)
        for start in range(0, len(order), BATCH):
            rows = order[start:start + BATCH]
            x = jitter(as_input(rows)[:, None])[:, 0]  # the jitter takes (B, T, cameras, H, W)
            loss = (model(x) - target[rows]).pow(2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    model.eval()
    test_rows = np.flatnonzero(~is_train)
    with torch.no_grad():
        pred = torch.cat([model(as_input(test_rows[a:a + 256])) for a in range(0, len(test_rows), 256)]).numpy()
    return pred * std + mean
