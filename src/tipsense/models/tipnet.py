"""TipNet: tipsense's own estimator, designed for one CPU core or a Jetson Nano and for this camera.

What the camera sees is a black tube whose far end (the socket on the base) moves across the
image as the finger bends: the answer is *where* the bright base sits in the image, not what
texture it has. So TipNet

- reads a small grey image per camera: the decoder's luma plane reduced by an integer factor with
  a box filter (read in place, 0.06 ms for 480x360 -> 120x90; see ``preprocess.luma_small``)
  instead of an antialiased colour resize to 224x224 (the seed's 0.3 ms resize alone cost as much
  as the whole of TipNet);
- standardises the pixels with the training frames' statistics, or (``input_norm="image"``)
  each image with its own mean and spread, for rigs whose lighting changes between takes;
- runs a shared three-layer trunk over every camera, the seed's SimpleCNN shape at 120x90: a 5x5
  stride-2 convolution and two 3x3 ones (16, 32, 64 channels), each followed by a 2x2 max (7.1 M
  multiply-adds per camera, a 7x5 map), read flat (``spatial="flat"``: every cell in its place).
  The former default, a learned 4x4 patch projection and 8/16/32 channels (``stem="patch4"``,
  1.6 M), read less where the slits warp at large bends (docs/models.md). Vision alone, the
  former strided trunk with a spatial soft-argmax (``spatial="softargmax"``, K heatmaps whose
  expected image coordinates are the features; the defaults of model folders written before,
  ``FORMER_DEFAULT_ARCH``) missed even its training takes; the maxes fixed that (docs/models.md).
  Beside either head, a global average of the trunk's channels (brightness, leak light);
- fuses the cameras and the servo angle (optional, normalised with training statistics; with
  ``servo_history`` the features of its last 2 s, see ``tipsense.data.servo_history``) into one
  per-frame embedding, and carries the recent past in a GRU cell whose state is an explicit input
  and output: the cost per new frame is constant, and an invalid frame (flash, gap) leaves the state
  untouched instead of being fed as if valid;
- (``fusion="gated"``, the default) keeps a second position estimate from each frame's image
  features alone, the camera-only estimate, and a per-axis gate that moves the fused estimate towards
  it, reading only how far the two disagree. Under contact the servo angle lies and the fused
  estimate follows it; the camera-only estimate does not. Training fits the image path frame by frame
  first and then keeps it fixed (tipsense.learn.vision_first), both estimates supervised;
- predicts the tip position (mm, de-standardised inside the network) and its orientation as a 6D
  rotation (two matrix columns, Gram-Schmidt orthonormalised; continuous, unlike a quaternion),
  returned as a rotation matrix.

- says how far to trust each estimate: the head also predicts a log standard deviation per
  position axis and one for the orientation (trained with a Gaussian negative log-likelihood on
  errors whose mean is detached, so the uncertainty never pulls the estimate), scaled by one
  temperature per output fitted on the validation split (``sigma_scale`` buffers);
- measures how familiar the cameras' image features are: the mean squared standardised distance
  of each feature from the training frames' mean (``novelty``, about 1 for frames like the training
  data), and apart from them the same of each image's own mean and spread. A frame
  further than ``novelty_drop`` (a few times the limit above which the host flags a frame
  unfamiliar, both set on the validation split) is treated like an invalid one;
- coasts through invalid frames: the image features of a frame marked invalid (or dropped) are
  replaced by a learned "no image" vector, so the estimate comes from the held state and the servo
  angle (training drops runs of frames this way), and the state is not updated.

All normalisation statistics are buffers of the module (saved in ``model.safetensors`` beside the
weights), so training, evaluation, the ONNX graph and the live estimator share one definition.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ..data.servo_history import SERVO_HISTORY_SIZE
from .tipnet_parts import SpatialSoftArgmax, conv_layer, map_size, rotation_from_6d

# log-sigma is clamped: exp(-7) of a standard deviation is far below any error a camera makes, and
# exp(4) ~ 55 standard deviations is "no idea"; outside that the NLL only destabilises training.
LOG_SIGMA_RANGE = (-7.0, 4.0)
# An image's standard deviation (on 0..1 pixels) below this is no pattern at all (a flat frame is
# flagged corrupt by the checks); the floor keeps its standardisation finite.
IMAGE_STD_FLOOR = 0.01
GATE_HIDDEN = 16  # fusion "gated": the gate's width (it reads 4 numbers)
NO_LIMIT = 1e30  # novelty_drop before calibration: no frame is dropped (finite, for ONNX)
# The constructor's defaults before the pooled trunk, the servo history and the gate became them:
# a model.json that leaves an option out was written with these (registry.load_model).
FORMER_DEFAULT_ARCH = {"stem": "patch4", "widths": [16, 32, 32], "strides": [4, 2, 1], "servo_history": False,
                       "spatial": "softargmax", "max_pools": None, "fusion": "single"}


def _former_names(state_dict, prefix, *_):
    """Weights saved before the camera-only estimate's head had its name load under it, and before
    the novelty limit that drops a frame was told apart from the one that flags it (they were one,
    ``novelty_limit``)."""
    for key in [k for k in state_dict if k.startswith(prefix + "vision_head.")]:
        state_dict[prefix + "camera_only_head." + key[len(prefix + "vision_head."):]] = state_dict.pop(key)
    if prefix + "novelty_limit" in state_dict:
        state_dict[prefix + "novelty_drop"] = state_dict.pop(prefix + "novelty_limit")


class TipNetOutput(NamedTuple):
    """What TipNet says about each frame (leading dims (B, T) for windows, (1,) for one step)."""

    pos: torch.Tensor  # (..., 3) mm
    rot: torch.Tensor | None  # (..., 3, 3), None for a model without orientation
    state: torch.Tensor  # (B, hidden) after the last frame
    sigma_mm: torch.Tensor  # (..., 3) one standard deviation per axis, mm
    sigma_deg: torch.Tensor  # (...,) one standard deviation of the orientation per axis, degrees
    novelty: torch.Tensor  # (...,) standardised distance of the image features from the training frames'
    used: torch.Tensor  # (...,) 1 where the frame updated the state (valid and familiar), else 0
    run: torch.Tensor  # (B,) frames in a row not used, at the end (carry it into the next window)
    features: torch.Tensor | None = None  # (B, T, features) the image features the network reads (forward only)
    # (B, T, 2, 3) with fusion "gated" (forward only): the standardised positions of the fused
    # estimate and of the camera-only estimate, before the gate mixes them (training supervises both)
    experts: torch.Tensor | None = None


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
        widths: tuple[int, ...] = (16, 32, 64),
        strides: tuple[int, ...] | None = (2, 1, 1),
        keypoints: int = 16,
        hidden: int = 64,
        pool: int = 1,
        stem: str = "conv",
        appearance: bool = True,
        input_norm: str = "dataset",
        novelty_image_stats: bool = True,
        servo_history: bool = True,
        spatial: str = "flat",
        map_channels: int = 8,
        max_pools: tuple[int, ...] | None = (2, 2, 2),
        fusion: str = "gated",
    ):
        super().__init__()
        # every architecture option, as model.json's "arch" records it (so a run folder keeps loading
        # when a default changes; registry.load_model fills in what older files left out)
        self.options = {"cameras": int(cameras), "servo": bool(servo), "temporal": temporal,
                        "orientation": bool(orientation), "widths": [int(w) for w in widths],
                        "strides": None if strides is None else [int(v) for v in strides],
                        "keypoints": int(keypoints), "hidden": int(hidden), "pool": int(pool), "stem": stem,
                        "appearance": bool(appearance), "input_norm": input_norm,
                        "novelty_image_stats": bool(novelty_image_stats),
                        "servo_history": bool(servo_history) and bool(servo), "spatial": spatial,
                        "max_pools": None if max_pools is None else [int(v) for v in max_pools], "fusion": fusion}
        if spatial == "map":  # measured and off (docs/experiments.md, 2026-12-21), kept for the folders that have it
            self.options["map_channels"] = int(map_channels)
        if temporal not in ("gru", "none"):
            raise ValueError(f"temporal must be 'gru' or 'none', got {temporal!r}")
        if outputs != 3:
            raise ValueError("TipNet predicts x, y, z (and orientation separately)")
        self.cameras, self.use_servo, self.temporal, self.orientation = int(cameras), bool(servo), temporal, bool(orientation)
        self.hidden, self.pool = int(hidden), int(pool)
        if input_norm not in ("image", "dataset"):
            raise ValueError(f"input_norm must be 'image' or 'dataset', got {input_norm!r}")
        self.input_norm = input_norm
        if stem not in ("conv", "patch4"):
            raise ValueError(f"stem must be 'conv' or 'patch4', got {stem!r}")
        pools = tuple(max_pools) if max_pools is not None else (1,) * len(tuple(widths))
        if len(pools) != len(tuple(widths)) or any(v not in (1, 2) for v in pools):
            raise ValueError(f"max_pools needs a 1 (none) or 2 (2x2 max) per layer, got {max_pools!r}")
        layers, c_in = [], 1
        strides = tuple(strides) if strides is not None else (2,) * len(tuple(widths))
        for i, (w, st, mp) in enumerate(zip(tuple(widths), strides, pools)):
            if i == 0 and stem == "patch4":
                # a learned 4x4 patch projection: every pixel feeds the first layer once (no
                # averaging), at the cost of one small matrix product per patch
                layers.append(nn.Sequential(nn.Conv2d(1, w, 4, stride=4, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)))
            else:
                layers.append(conv_layer(c_in, w, 5 if i == 0 else 3, st))
            if mp == 2 and min(map_size(layers, input_size, self.pool)) >= 2:
                # a 2x2 max after the layer, as the seed's networks have one after each: the
                # strongest response in each cell survives a shift of a pixel and each take's texture
                # (a map already under 2 pixels, from a tiny test input, is not pooled further)
                layers[-1].append(nn.MaxPool2d(2))
            c_in = w
        self.trunk = nn.Sequential(*layers)
        self._channels_last = False  # see channels_last()
        width, height = input_size
        with torch.no_grad():
            h, w = self.trunk(torch.zeros(1, 1, height // self.pool, width // self.pool)).shape[-2:]
        if spatial == "softargmax":
            self.keypoints = SpatialSoftArgmax(c_in, keypoints, (h, w))
            spatial_size = 2 * keypoints
        elif spatial == "map":
            # the whole map, squeezed to a few channels and flattened: every cell keeps its place,
            # as the seed's fully connected head reads it, at h*w*map_channels*hidden multiply-adds
            self.keypoints = nn.Sequential(nn.Conv2d(c_in, map_channels, 1), nn.ReLU(inplace=True), nn.Flatten(1))
            spatial_size = int(map_channels) * h * w
        elif spatial == "flat":
            # the trunk's last map as it is, every cell and channel in its place (the seed's FC
            # head reads its map this way); meant for a small map (the pooled trunk's 7x5)
            self.keypoints = nn.Flatten(1)
            spatial_size = c_in * h * w
        else:
            raise ValueError(f"spatial must be 'softargmax', 'map' or 'flat', got {spatial!r}")
        # appearance: the trunk's channel means beside the keypoints (brightness, leak light)
        self.appearance = bool(appearance)
        per_camera = spatial_size + (c_in if self.appearance else 0)
        self.features = self.cameras * per_camera  # image features per frame, all cameras
        # Novelty also watches each image's own mean and spread (a much brighter room must stand
        # out). A per-image standardised input hides them from the network; with the dataset's
        # standardisation they reach it, but whether the learned features move with them is the
        # training's luck (the same run with and without the weight average could flag most or none
        # of a much brighter room's frames). ``novelty_image_stats=False``: the
        # features alone, as model folders written before this option score them.
        self.image_stats = input_norm == "image" or bool(novelty_image_stats)
        self.novelty_size = self.features + (2 * self.cameras if self.image_stats else 0)
        # What a frame that must not be trusted contributes instead of its image features (learned).
        self.no_image = nn.Parameter(torch.zeros(self.features))
        # The servo input: the present angle, or (servo_history) the features of its recent past
        # (tipsense.data.servo_history: lags, changes, play operators, averages), each standardised.
        self.servo_history = bool(servo_history) and self.use_servo
        self.servo_size = (SERVO_HISTORY_SIZE if self.servo_history else 1) if self.use_servo else 0
        self.embed = nn.Sequential(nn.Linear(self.features + self.servo_size, hidden), nn.ReLU(inplace=True))
        self.gru = nn.GRUCell(hidden, hidden) if temporal == "gru" else None
        # position (3), 6D rotation (6), log-sigma of position (3) and of orientation (1)
        n_out = 3 + 6 * self.orientation + 3 + 1
        self.head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, n_out))
        # fusion "gated": a second estimate from this frame's image features alone (no servo, no
        # recent past), and a per-axis gate that moves the fused estimate towards it. The gate reads
        # how far the two disagree, which is what contact looks like from inside: the servo angle's
        # history says one pose, the camera another. Where the servo lies, a camera-only estimate
        # held apart is what the output can fall back on.
        if fusion not in ("single", "gated"):
            raise ValueError(f"fusion must be 'single' or 'gated', got {fusion!r}")
        self.gated = fusion == "gated"
        if self.gated:
            # the camera-only estimate's head (named vision_head in model folders written before)
            self.camera_only_head = nn.Sequential(nn.Linear(self.features, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 3))
            # The gate reads the disagreement alone (per axis and in all, in target standard
            # deviations), not the frame's embedding: given the embedding too it learnt which
            # training takes were in contact, and stayed shut on an unseen contact take whose
            # camera-only estimate was far closer to the truth (docs/experiments.md).
            self.gate = nn.Sequential(nn.Linear(4, GATE_HIDDEN), nn.ReLU(inplace=True), nn.Linear(GATE_HIDDEN, 3))
        # Statistics of the training split (set by train before the first step; saved with the weights).
        self.register_buffer("image_mean", torch.zeros(()))
        self.register_buffer("image_std", torch.ones(()))
        servo_shape = (self.servo_size,) if self.servo_history else ()
        self.register_buffer("servo_mean", torch.zeros(servo_shape))
        self.register_buffer("servo_std", torch.ones(servo_shape))
        self.register_buffer("target_mean", torch.zeros(3))
        self.register_buffer("target_std", torch.ones(3))
        # Set after training by tipsense.uncertainty.calibrate (validation split); until then the raw
        # head: sigma in target standard deviations, and no frame dropped.
        self.register_buffer("sigma_scale", torch.ones(3))  # mm per unit of exp(log-sigma), per axis
        self.register_buffer("sigma_rot_scale", torch.tensor(math.degrees(1.0)))  # degrees per unit
        self.register_buffer("novelty_mean", torch.zeros(self.novelty_size))
        self.register_buffer("novelty_scale", torch.ones(self.novelty_size))
        self.register_buffer("novelty_drop", torch.tensor(NO_LIMIT))
        self._register_load_state_dict_pre_hook(_former_names)

    # -------------------------------------------------------------------------------- parts

    def set_statistics(self, *, image_mean: float, image_std: float, target_mean, target_std,
                       servo_mean: float = 0.0, servo_std: float = 1.0) -> None:
        with torch.no_grad():
            self.image_mean.fill_(float(image_mean))
            self.image_std.fill_(float(image_std))
            self.servo_mean.copy_(torch.as_tensor(servo_mean, dtype=torch.float32).expand_as(self.servo_mean))
            self.servo_std.copy_(torch.as_tensor(servo_std, dtype=torch.float32).expand_as(self.servo_std))
            self.target_mean.copy_(torch.as_tensor(target_mean, dtype=torch.float32))
            self.target_std.copy_(torch.as_tensor(target_std, dtype=torch.float32))
            self.sigma_scale.copy_(self.target_std)

    def image_features(self, x01: torch.Tensor) -> torch.Tensor:
        """(N, cameras, H, W) grey in [0, 1] -> (N, novelty_size): keypoints + channel means per
        camera (the first ``features``, what the network reads), then (``image_stats``) each
        camera's image mean and standard deviation (read by the novelty test only)."""
        n = x01.shape[0]
        x = x01.reshape(n * self.cameras, 1, *x01.shape[-2:])
        mean = std = None
        if self.image_stats:  # always with input_norm "image", which standardises by them
            mean = x.mean(dim=(2, 3), keepdim=True)
            std = (x - mean).pow(2).mean(dim=(2, 3), keepdim=True).sqrt()
        if self.input_norm == "image":
            # Each image standardised on its own, for rigs whose lighting changes between takes (a
            # dark room shows the base alone, lab lights the whole slit pattern). Measured, it is no
            # better on the whole (better on one study, worse on others; docs/experiments.md), so it
            # is an option.
            x = (x - mean) / (std + IMAGE_STD_FLOOR)
        else:
            x = (x - self.image_mean) / self.image_std
        if self.pool > 1:
            x = F.avg_pool2d(x, self.pool)
        if self._channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self._features(self.trunk(x), mean, std, n)

    def channels_last(self) -> "TipNet":
        """Keep the trunk's maps channels-last (NHWC) from here on. On a CPU the 2x2 maxes and the
        BatchNorms over the first layer's wide map then run about 3x faster, which is most of a
        training step (training calls this; the weights it saves and the ONNX graph are the same)."""
        self.trunk.to(memory_format=torch.channels_last)
        self._channels_last = True
        return self

    def _features(self, feat: torch.Tensor, mean: torch.Tensor | None, std: torch.Tensor | None, n: int) -> torch.Tensor:
        """The trunk's map (n * cameras, C, h, w) and each image's mean and spread -> (n, novelty_size)."""
        parts = [self.keypoints(feat)] + ([feat.mean(dim=(2, 3))] if self.appearance else [])
        z = torch.cat(parts, dim=1).reshape(n, -1)
        if self.image_stats:
            z = torch.cat([z, torch.cat([mean, std], dim=1).reshape(n, -1)], dim=1)
        return z

    def _foldable(self) -> bool:
        """Whether the dataset standardisation can ride in the first layer's weights: an affine map
        of the pixels into a convolution without padding (the patch stem) is exact there."""
        return self.input_norm == "dataset" and self.pool == 1 and self.options["stem"] == "patch4"

    def live_image_features(self, levels: torch.Tensor) -> torch.Tensor:
        """:meth:`image_features` of (N, cameras, H, W) pixel levels 0..255 (float), as the live graph
        computes them: the /255 and the standardisation folded into the first layer's weights and
        bias (constants once exported), so no pass over the full images is spent on arithmetic the
        first layer can absorb (three of them, about 15 us a frame)."""
        if not self._foldable():
            return self.image_features(levels / 255.0)
        n = levels.shape[0]
        x = levels.reshape(n * self.cameras, 1, *levels.shape[-2:])
        mean = std = None
        if self.image_stats:
            m = x.mean(dim=(2, 3), keepdim=True)
            d = x - m  # centred first: E[x^2] - E[x]^2 cancels away in float32 on a flash's flat frame
            mean, std = m / 255.0, (d * d).mean(dim=(2, 3), keepdim=True).sqrt() / 255.0
        stem = self.trunk[0][0]
        gain = 1.0 / (255.0 * self.image_std)  # (levels / 255 - mean) / std = levels * gain + offset
        offset = -self.image_mean / self.image_std
        y = F.conv2d(x, stem.weight * gain, offset * stem.weight.sum(dim=(1, 2, 3)), stride=stem.stride)
        feat = self.trunk[1:](self.trunk[0][1:](y))
        return self._features(feat, mean, std, n)

    def novelty(self, z: torch.Tensor) -> torch.Tensor:
        """(N, novelty_size) -> (N,): mean squared standardised distance from the training features
        (~1 for frames like them). The images' own mean and spread (``image_stats``) are scored
        apart and the larger score counts: averaged in with the network's many features, a room
        twice as bright would not register."""
        d2 = ((z - self.novelty_mean) * self.novelty_scale).pow(2)
        if self.novelty_size == self.features:
            return d2.mean(dim=1)
        return torch.maximum(d2[:, :self.features].mean(dim=1), d2[:, self.features:].mean(dim=1))

    def embed_frames(self, z: torch.Tensor, servo_deg: torch.Tensor | None, used: torch.Tensor) -> torch.Tensor:
        """Image features (N, novelty_size; the network reads the first ``features``) + servo (N,) or
        (N, SERVO_HISTORY_SIZE) -> (N, hidden); frames not ``used`` (0/1, (N,)) contribute the learned no-image vector
        instead of their features."""
        z = self.masked_features(z, used)
        if self.use_servo:
            if servo_deg is None:
                raise ValueError("this TipNet was trained with the servo angle; pass servo_deg")
            z = torch.cat([z, ((servo_deg.reshape(z.shape[0], -1) - self.servo_mean) / self.servo_std)], dim=1)
        return self.embed(z)

    def masked_features(self, z: torch.Tensor, used: torch.Tensor) -> torch.Tensor:
        """The image features the network reads: a frame's own where ``used``, else the learned no-image vector."""
        u = used.reshape(-1, 1).to(z.dtype)
        z = u * z[:, :self.features] + (1 - u) * self.no_image
        return z

    def camera_only_estimate(self, z: torch.Tensor, used: torch.Tensor) -> torch.Tensor | None:
        """fusion "gated": the camera-only estimate, the standardised position (N, 3) from each frame's
        image features alone; else None."""
        return self.camera_only_head(self.masked_features(z, used)) if self.gated else None

    def mix(self, fused: torch.Tensor, camera: torch.Tensor, used: torch.Tensor | None = None):
        """fusion "gated": standardised fused and camera-only positions (N, 3) -> the gated position
        (N, 3) and the gate (N, 3), 0 where a frame is not ``used``."""
        gap = (camera - fused).abs()
        g = torch.sigmoid(self.gate(torch.cat([gap, gap.pow(2).sum(1, keepdim=True).sqrt()], dim=1)))
        if used is not None:
            g = g * used.reshape(-1, 1).to(g.dtype)
        return fused + g * (camera - fused), g

    def usable(self, novelty: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """1 where a frame is valid and no further from the training frames than ``novelty_drop``."""
        return valid.reshape(-1).to(novelty.dtype) * (novelty <= self.novelty_drop).to(novelty.dtype)

    def update(self, e: torch.Tensor, h: torch.Tensor, used: torch.Tensor) -> torch.Tensor:
        """One step of the recent-past state; a frame not used keeps the previous state."""
        if self.gru is None:
            return h
        h_new = self.gru(e, h)
        v = used.reshape(-1, 1).to(h.dtype)
        return v * h_new + (1 - v) * h

    def readout(self, e: torch.Tensor, h: torch.Tensor, camera: torch.Tensor | None = None,
                used: torch.Tensor | None = None, experts: list | None = None):
        """-> position (N, 3) mm, rotation (N, 3, 3) or None, sigma (N, 3) mm, sigma (N,) degrees.

        ``camera`` (fusion "gated"): :meth:`camera_only_estimate` of the same frames, mixed in by the gate
        where the frame is ``used`` (an unused frame's camera says nothing); ``experts``, when a list,
        gets the (N, 2, 3) standardised fused and camera-only positions."""
        out = self.head(torch.cat([e, h], dim=1))
        pos_std = out[:, :3]
        k = 3
        rot = None
        if self.orientation:
            rot = rotation_from_6d(out[:, 3:9])
            k = 9
        lo, hi = LOG_SIGMA_RANGE
        log_sigma = out[:, k:k + 4].clamp(lo, hi)
        sigma = log_sigma[:, :3].exp()
        if camera is not None:
            if experts is not None:
                experts.append(torch.stack([pos_std, camera], dim=1))
            fused = pos_std
            pos_std = self.mix(fused, camera, used)[0]
            # Where the two estimates disagree, the truth may lie anywhere near either: the gap
            # joins the sigma, so a frame the camera and the servo's history tell apart is not
            # reported as certain. Outside training only: on the training takes the two agree
            # (both fitted them), and in the training loss the gap term cost accuracy
            # (docs/uncertainty.md). The calibration,
            # in eval mode, fits the temperatures to the sigma with the gap.
            if not self.training:
                u = 1.0 if used is None else used.reshape(-1, 1).to(sigma.dtype)
                sigma = (sigma.pow(2) + ((camera - fused).abs() * u).pow(2)).sqrt()
        pos = pos_std * self.target_std + self.target_mean
        return pos, rot, sigma * self.sigma_scale, log_sigma[:, 3].exp() * self.sigma_rot_scale

    # ------------------------------------------------------------------------------ forward

    def initial_state(self, batch: int = 1, device=None) -> torch.Tensor:
        return torch.zeros(batch, self.hidden, device=device)

    def forward(self, x01: torch.Tensor, servo_deg: torch.Tensor | None = None, valid: torch.Tensor | None = None,
                h0: torch.Tensor | None = None, *, coast_limit: int | None = None,
                run0: torch.Tensor | None = None) -> TipNetOutput:
        """Windows of frames, run causally one step at a time, exactly as the live estimator does.

        x01: (B, T, cameras, H, W) grey in [0, 1]; servo_deg: (B, T), or (B, T, SERVO_HISTORY_SIZE)
        features with ``servo_history``; valid: (B, T) bool.
        ``coast_limit``: after more than this many frames in a row that are not used, the state is
        reset to zero (from the next frame on), as the live estimator does; ``run0`` is the count
        carried in from the previous window of the same take. Returns a
        :class:`TipNetOutput` with leading dims (B, T) and the final state (B, hidden).
        """
        b, t = x01.shape[:2]
        z = self.image_features(x01.reshape(b * t, *x01.shape[2:]))
        valid = torch.ones(b, t, dtype=torch.bool, device=x01.device) if valid is None else valid
        novelty = self.novelty(z)
        used = self.usable(novelty, valid.reshape(-1))
        e_all = self.embed_frames(z, None if servo_deg is None else servo_deg.reshape(b * t, -1), used).reshape(b, t, -1)
        v_all = self.camera_only_estimate(z, used)
        v_all = None if v_all is None else v_all.reshape(b, t, 3)
        used = used.reshape(b, t)
        h = self.initial_state(b, x01.device) if h0 is None else h0
        run = torch.zeros(b, device=x01.device) if run0 is None else run0  # frames in a row not used
        outs, experts = [], []
        for k in range(t):
            h = self.update(e_all[:, k], h, used[:, k])
            outs.append(self.readout(e_all[:, k], h, None if v_all is None else v_all[:, k], used[:, k], experts))
            run = (run + 1) * (1 - used[:, k])
            if coast_limit is not None:
                h = h * (run <= coast_limit).to(h.dtype).reshape(-1, 1)
        pos, rot, sig, sig_r = (torch.stack(part, 1) if part[0] is not None else None for part in zip(*outs))
        return TipNetOutput(pos, rot, h, sig, sig_r, novelty.reshape(b, t), used, run,
                            z[:, :self.features].reshape(b, t, -1), torch.stack(experts, 1) if experts else None)

    def step(self, frames_u8: torch.Tensor, servo_deg: torch.Tensor | None, h: torch.Tensor, valid: torch.Tensor):
        """One live frame: (1, cameras, H, W) uint8 -> position (1, 3) mm, rotation (1, 3, 3), state,
        sigma (1, 3) mm, sigma (1,) degrees, novelty (1,).

        This is the graph ``tipsense export`` writes: uint8 in, millimetres out, state explicit. The
        caller resets the state after a long run of unused frames (see tipsense.data.validity)."""
        z = self.live_image_features(frames_u8.float())
        novelty = self.novelty(z)
        used = self.usable(novelty, valid)
        e = self.embed_frames(z, servo_deg, used)
        h = self.update(e, h, used)
        pos, rot, sig, sig_r = self.readout(e, h, self.camera_only_estimate(z, used), used)
        if rot is None:
            rot = torch.eye(3, device=pos.device).expand(pos.shape[0], 3, 3)
        return pos, rot, h, sig, sig_r, novelty
