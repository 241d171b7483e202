"""TipNet: tipsense's own estimator, designed for one CPU core or a Jetson Nano and for this camera.

What the camera sees is a black tube whose far end (the socket on the base) moves across the
image as the finger bends: the answer is *where* the bright base sits in the image, not what
texture it has. So TipNet

- reads a small grey image per camera: the decoder's luma plane reduced by an integer factor with
  an area filter (FFmpeg's swscale, 0.04 ms for 480x360 -> 120x90; see ``preprocess.luma_small``)
  instead of an antialiased colour resize to 224x224 (the seed's 0.3 ms resize alone cost as much
  as the whole of TipNet);
- runs a shared three-layer trunk over every camera (a learned 4x4 patch projection, then a
  stride-2 and a stride-1 3x3 convolution: 2.4 M multiply-adds per camera, a 15x11 map), then a
  spatial soft-argmax: K learned
  heatmaps whose expected (u, v) image coordinates are features that move continuously with the
  base in the image (a fully connected head must learn that map, and under-reaches at the bends it
  saw least), beside a global average of the trunk's channels (brightness, leak light);
- fuses the cameras and the servo angle (optional, normalised with training statistics) into one
  per-frame embedding, and carries the recent past in a GRU cell whose state is an explicit input
  and output: the cost per new frame is constant, and an invalid frame (flash, gap) leaves the state
  untouched instead of being fed as if valid;
- predicts the tip position (mm, de-standardised inside the network) and its orientation as a 6D
  rotation (two matrix columns, Gram-Schmidt orthonormalised; continuous, unlike a quaternion),
  returned as a rotation matrix.

All normalisation statistics are buffers of the module (saved in ``model.safetensors`` beside the
weights), so training, evaluation, the ONNX graph and the live estimator share one definition.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def rotation_from_6d(a: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two 3-vectors; they become matrix columns."""
    a1, a2 = a[..., 0:3], a[..., 3:6]
    b1 = F.normalize(a1, dim=-1, eps=1e-6)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-6)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


class SpatialSoftArgmax(nn.Module):
    """(N, C, h, w) -> (N, 2K): the expected (u, v) in [-1, 1] of K softmax heatmaps."""

    def __init__(self, channels: int, keypoints: int, size_hw: tuple[int, int]):
        super().__init__()
        self.heat = nn.Conv2d(channels, keypoints, 1)
        h, w = size_hw
        v, u = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("grid", torch.stack([u.reshape(-1), v.reshape(-1)], dim=1), persistent=False)  # (h*w, 2)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        heat = self.heat(feat).flatten(2)  # (N, K, h*w)
        p = torch.softmax(heat, dim=-1)
        return (p @ self.grid).flatten(1)  # (N, 2K)


def _conv(c_in: int, c_out: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class TipNet(nn.Module):
    """Cameras (+ servo) over time -> tip position (mm) and rotation matrix in frame B."""

    def __init__(
        self,
        outputs: int = 3,
        input_size: tuple[int, int] = (120, 90),
        *,
        cameras: int = 2,
        servo: bool = True,
        temporal: str = "gru",
        orientation: bool = True,
        widths: tuple[int, ...] = (16, 32, 32),
        strides: tuple[int, ...] | None = (4, 2, 1),
        keypoints: int = 16,
        hidden: int = 64,
        pool: int = 1,
        stem: str = "patch4",
    ):
        super().__init__()
        # every architecture option, as model.json's "arch" records it (so a run folder keeps loading
        # when a default changes)
        self.options = {"cameras": int(cameras), "servo": bool(servo), "temporal": temporal,
                        "orientation": bool(orientation), "widths": [int(w) for w in widths],
                        "strides": None if strides is None else [int(v) for v in strides],
                        "keypoints": int(keypoints), "hidden": int(hidden), "pool": int(pool), "stem": stem}
        if temporal not in ("gru", "none"):
            raise ValueError(f"temporal must be 'gru' or 'none', got {temporal!r}")
        if outputs != 3:
            raise ValueError("TipNet predicts x, y, z (and orientation separately)")
        self.cameras, self.use_servo, self.temporal, self.orientation = int(cameras), bool(servo), temporal, bool(orientation)
        self.hidden, self.pool = int(hidden), int(pool)
        if stem not in ("conv", "patch4"):
            raise ValueError(f"stem must be 'conv' or 'patch4', got {stem!r}")
        layers, c_in = [], 1
        strides = tuple(strides) if strides is not None else (2,) * len(tuple(widths))
        for i, (w, st) in enumerate(zip(tuple(widths), strides)):
            if i == 0 and stem == "patch4":
                # a learned 4x4 patch projection: every pixel feeds the first layer once (no
                # averaging), at the cost of one small matrix product per patch
                layers.append(nn.Sequential(nn.Conv2d(1, w, 4, stride=4, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)))
            else:
                layers.append(_conv(c_in, w, 5 if i == 0 else 3, st))
            c_in = w
        self.trunk = nn.Sequential(*layers)
        width, height = input_size
        with torch.no_grad():
            h, w = self.trunk(torch.zeros(1, 1, height // self.pool, width // self.pool)).shape[-2:]
        self.keypoints = SpatialSoftArgmax(c_in, keypoints, (h, w))
        per_camera = 2 * keypoints + c_in
        self.embed = nn.Sequential(nn.Linear(self.cameras * per_camera + int(self.use_servo), hidden), nn.ReLU(inplace=True))
        self.gru = nn.GRUCell(hidden, hidden) if temporal == "gru" else None
        n_out = 3 + (6 if self.orientation else 0)
        self.head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, n_out))
        # Statistics of the training split (set by train before the first step; saved with the weights).
        self.register_buffer("image_mean", torch.zeros(()))
        self.register_buffer("image_std", torch.ones(()))
        self.register_buffer("servo_mean", torch.zeros(()))
        self.register_buffer("servo_std", torch.ones(()))
        self.register_buffer("target_mean", torch.zeros(3))
        self.register_buffer("target_std", torch.ones(3))

    # -------------------------------------------------------------------------------- parts

    def set_statistics(self, *, image_mean: float, image_std: float, target_mean, target_std,
                       servo_mean: float = 0.0, servo_std: float = 1.0) -> None:
        with torch.no_grad():
            self.image_mean.fill_(float(image_mean))
            self.image_std.fill_(float(image_std))
            self.servo_mean.fill_(float(servo_mean))
            self.servo_std.fill_(float(servo_std))
            self.target_mean.copy_(torch.as_tensor(target_mean, dtype=torch.float32))
            self.target_std.copy_(torch.as_tensor(target_std, dtype=torch.float32))

    def embed_frames(self, x01: torch.Tensor, servo_deg: torch.Tensor | None) -> torch.Tensor:
        """(N, cameras, H, W) grey in [0, 1] (+ (N,) servo degrees) -> (N, hidden) embeddings."""
        n = x01.shape[0]
        x = (x01.reshape(n * self.cameras, 1, *x01.shape[-2:]) - self.image_mean) / self.image_std
        if self.pool > 1:
            x = F.avg_pool2d(x, self.pool)
        feat = self.trunk(x)
        per_cam = torch.cat([self.keypoints(feat), feat.mean(dim=(2, 3))], dim=1)
        z = per_cam.reshape(n, -1)
        if self.use_servo:
            if servo_deg is None:
                raise ValueError("this TipNet was trained with the servo angle; pass servo_deg")
            z = torch.cat([z, ((servo_deg.reshape(n, 1) - self.servo_mean) / self.servo_std)], dim=1)
        return self.embed(z)

    def update(self, e: torch.Tensor, h: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """One step of the recent-past state; an invalid frame keeps the previous state."""
        if self.gru is None:
            return h
        h_new = self.gru(e, h)
        v = valid.reshape(-1, 1).to(h.dtype)
        return v * h_new + (1 - v) * h

    def readout(self, e: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        out = self.head(torch.cat([e, h], dim=1))
        pos = out[:, :3] * self.target_std + self.target_mean
        rot = rotation_from_6d(out[:, 3:9]) if self.orientation else None
        return pos, rot

    # ------------------------------------------------------------------------------ forward

    def initial_state(self, batch: int = 1, device=None) -> torch.Tensor:
        return torch.zeros(batch, self.hidden, device=device)

    def forward(self, x01: torch.Tensor, servo_deg: torch.Tensor | None = None, valid: torch.Tensor | None = None,
                h0: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """Windows of frames, run causally one step at a time, exactly as the live estimator does.

        x01: (B, T, cameras, H, W) grey in [0, 1]; servo_deg: (B, T); valid: (B, T) bool.
        Returns position (B, T, 3) mm, rotation (B, T, 3, 3) or None, and the final state (B, hidden).
        """
        b, t = x01.shape[:2]
        e_all = self.embed_frames(x01.reshape(b * t, *x01.shape[2:]),
                                  None if servo_deg is None else servo_deg.reshape(b * t)).reshape(b, t, -1)
        valid = torch.ones(b, t, dtype=torch.bool, device=x01.device) if valid is None else valid
        h = self.initial_state(b, x01.device) if h0 is None else h0
        pos, rot = [], []
        for k in range(t):
            h = self.update(e_all[:, k], h, valid[:, k])
            p, r = self.readout(e_all[:, k], h)
            pos.append(p)
            rot.append(r)
        rot_out = torch.stack(rot, 1) if self.orientation else None
        return torch.stack(pos, 1), rot_out, h

    def step(self, frames_u8: torch.Tensor, servo_deg: torch.Tensor | None, h: torch.Tensor, valid: torch.Tensor):
        """One live frame: (1, cameras, H, W) uint8 -> position (1, 3) mm, rotation (1, 3, 3), state.

        This is the graph ``tipsense export`` writes: uint8 in, millimetres out, state explicit."""
        e = self.embed_frames(frames_u8.float() / 255.0, servo_deg)
        h = self.update(e, h, valid)
        pos, rot = self.readout(e, h)
        if rot is None:
            rot = torch.eye(3, device=pos.device).expand(pos.shape[0], 3, 3)
        return pos, rot, h
