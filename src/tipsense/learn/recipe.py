"""A training run's recipe: every setting of it in one frozen dataclass (TipNet's family and the
seed's), written whole into model.json as ``"recipe"`` and read back by ``--resume``.

A variant of a run is ``dataclasses.replace(TipNetRecipe(), field=value)``; why each default is what
it is, and what lost against it, is in docs/models.md and docs/experiments.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..data.dataset import SPLITS
from ..errors import InputError, TipsenseError
from ..models.tipnet import FORMER_DEFAULT_ARCH

# Vision first's length when the recipe does not name one: as many epochs as the run has, at most
# this many (a test's one-epoch run does one, the demo's 20 do 20).
VISION_FIRST_EPOCHS = 20
# Settings --resume may change: how far the run goes on and how patiently.
RESUMABLE = ("epochs", "patience")


@dataclass(frozen=True)
class TipNetRecipe:
    """How a TipNet run is trained (defaults: a new run's)."""

    split: str = "trajectory"  # trajectory, frame or time (tipsense.data.dataset.SPLITS)
    seed: int = 0  # the split, initialisation, window order and augmentation
    epochs: int = 30  # the most epochs of windows
    patience: int = 8  # epochs without a better validation figure before stopping
    stop_on: str = "score"  # "score" (position and orientation, see rollout) or "mse" (position, mm²)
    # the network (model.json "arch" holds all of its options, defaults included)
    cameras: tuple[str, ...] = ("cam0", "cam1")  # primary first
    servo: bool | None = None  # None: when the dataset has a servo log
    temporal: str = "gru"
    orientation: bool = True
    arch: dict[str, Any] = field(default_factory=dict)  # further TipNet options over its defaults
    # windows: the first burn_in frames of each only warm the state up (a window starts from zero)
    window: int = 32
    burn_in: int = 8
    batch_size: int = 8  # windows a step
    lr: float = 3e-3  # Adam, cosine decay over the planned epochs
    ema_decay: float = 0.9  # average of the weights that is validated and kept; 0: the raw weights
    # the loss: standardised position MSE, rotation-matrix MSE, the sigmas' Gaussian NLL, and each
    # estimate the gate mixes (fusion "gated") on its own
    rotation_weight: float = 1.0
    nll_weight: float = 1.0
    expert_weight: float = 1.0
    # what training does to a window so the network cannot lean on what the live path won't give it
    jitter: float = 0.2  # per-window brightness/contrast/gamma strength; 0: none
    servo_gain_sd: float = 0.08  # per-window servo gain error (builds differ in gain)
    servo_offset_sd_deg: float = 4.0  # per-window servo offset error (and in set)
    coast_share: float = 0.5  # windows with a run of frames marked invalid, to learn coasting
    # vision first: the image path fitted frame by frame before any window, then kept fixed.
    # None: min(epochs, VISION_FIRST_EPOCHS); 0: off (the windows then train the image path)
    vision_first_epochs: int | None = None
    vision_first_batch: int = 32  # single frames a step
    vision_first_lr: float = 1e-3
    # where the image path starts (tipsense.learn.pretrain): "twin", the weights tipsense ships,
    # pretrained on a twin corpus of many builds; "random", a random initialisation; or the path of
    # a safetensors file of its trunk and camera-only head written by `tipsense pretrain`
    image_path_init: str = "twin"

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "arch", {k: (list(v) if isinstance(v, tuple) else v) for k, v in dict(self.arch).items()})
        _check_common(self)
        if self.stop_on not in ("score", "mse"):
            raise TipsenseError(f"stop_on must be 'score' or 'mse', got {self.stop_on!r}")
        if not 0 <= self.burn_in < self.window:
            raise TipsenseError(f"burn_in ({self.burn_in}) must be at least 0 and below window ({self.window})")
        if not self.cameras:
            raise TipsenseError("--cameras names no camera")
        if not self.image_path_init:
            raise TipsenseError("--image-path-init needs twin, random or a weights file")
        if self.vision_first_epochs is not None and self.vision_first_epochs < 0:
            raise TipsenseError("--vision-epochs must be at least 0")
        if not 0.0 <= self.coast_share <= 1.0 or not 0.0 <= self.ema_decay < 1.0:
            raise TipsenseError("coast_share must lie in [0, 1] and ema_decay in [0, 1)")

    def resolved(self) -> TipNetRecipe:
        """The recipe with vision first's length fixed (what model.json records)."""
        if self.vision_first_epochs is not None:
            return self
        return dataclasses.replace(self, vision_first_epochs=min(self.epochs, VISION_FIRST_EPOCHS))


def arch_options(recipe: TipNetRecipe) -> dict[str, Any]:
    """What ``build_model`` needs of a TipNet recipe besides the input size."""
    return {"cameras": len(recipe.cameras), "servo": bool(recipe.servo), "temporal": recipe.temporal,
            "orientation": bool(recipe.orientation), **recipe.arch}


@dataclass(frozen=True)
class SeedRecipe:
    """How one of the seed's networks (SimpleCNN and its family) is trained: the seed's recipe."""

    split: str = "trajectory"
    seed: int = 0
    epochs: int = 30
    patience: int = 8  # epochs without a lower validation MSE (mm²)
    camera: str = "cam0"  # the camera whose frames it reads
    batch_size: int = 32  # frames a step (the global batch under torchrun)
    lr: float = 1e-3  # Adam, constant
    jitter: float = 0.2  # ColorJitter strength for brightness, contrast, saturation and hue; 0: none
    normalize: bool = True  # per-channel input normalisation with training-split statistics

    def __post_init__(self):
        _check_common(self)


def _check_common(r) -> None:
    if r.split not in SPLITS:
        raise TipsenseError(f"unknown split {r.split!r}; choose one of {', '.join(SPLITS)}")
    if r.epochs < 1 or r.batch_size < 1 or r.patience < 1:
        raise TipsenseError("--epochs, --batch-size and --patience must be at least 1")
    if r.jitter < 0 or r.lr <= 0:
        raise TipsenseError("--jitter must be at least 0 and --lr above 0")


Recipe = TipNetRecipe | SeedRecipe


def recipe_class(sequence: bool) -> type:
    return TipNetRecipe if sequence else SeedRecipe


def to_json(recipe: Recipe) -> dict[str, Any]:
    """Every field, JSON-ready (tuples as lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(recipe).items()}


def settings_for(cls: type, settings: dict[str, Any]) -> dict[str, Any]:
    """The given (not None) settings that are fields of ``cls``; those of the other family are
    ignored, as the CLI's options for one family are for the other."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in settings.items() if v is not None and k in names}


def new_recipe(cls: type, base: Recipe | None, settings: dict[str, Any]) -> Recipe:
    """``base`` (default: ``cls()``) with the given settings replaced."""
    base = cls() if base is None else base
    if not isinstance(base, cls):
        raise TipsenseError(f"a {type(base).__name__} does not train this model; pass a {cls.__name__}")
    given = settings_for(cls, settings)
    if "arch" in given:  # options over the base's, not instead of them
        given["arch"] = {**base.arch, **dict(given["arch"])}
    return dataclasses.replace(base, **given)


# Settings of runs written before the recipe, under the names their model.json "config" gave them,
# and the value each had to have for its run to be trained on today (the rest were deleted).
_OLD_NAMES = {"vision_pretrain_epochs": "vision_first_epochs"}
_DELETED_AT = {"freeze_vision": True, "vision_extreme_weight": 0.0, "gate_lr_factor": 1.0, "vision_lr_factor": 1.0}


def saved_recipe(cls: type, saved: dict[str, Any], where: Path) -> Recipe:
    """The recipe a run folder's checkpoint records (``recipe``, or the ``config`` of a run from
    before the recipe); an error naming ``where`` for a setting this version cannot train."""
    if "recipe" in saved:
        fields = dict(saved["recipe"])
    else:
        config = dict(saved.get("config", {}))
        for name, needed in _DELETED_AT.items():
            if name in config and config.pop(name) != needed and not (
                    name == "freeze_vision" and not config.get("vision_pretrain_epochs")):
                raise InputError(where, f"the run was trained with {name}, a setting since deleted "
                                        "(docs/experiments.md, 2026-12-24); start a new run")
        fields = {_OLD_NAMES.get(k, k): v for k, v in config.items() if k != "model"}
        if cls is TipNetRecipe:
            # an option its arch leaves out had the default of its day
            fields["arch"] = {**FORMER_DEFAULT_ARCH, **fields.get("arch", {})}
            fields.setdefault("vision_first_epochs", 0)  # older than vision first
            fields.setdefault("stop_on", "mse")  # older than the score
    if cls is TipNetRecipe and fields.get("image_path_init") is None:
        fields["image_path_init"] = "random"  # a run from before the shipped image path (or from a random one)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(fields) - names)
    if unknown:
        raise InputError(where, f"unknown training setting {unknown[0]!r} (written by another version of tipsense)")
    return cls(**fields)


def resumed_recipe(saved: Recipe, settings: dict[str, Any], where: Path) -> Recipe:
    """The saved recipe with the settings --resume may change; any other given setting must agree
    with it (an error naming the run folder otherwise)."""
    cls = type(saved)
    given = settings_for(cls, settings)
    for name, value in given.items():
        if name in RESUMABLE:
            continue
        have = getattr(saved, name)
        if name == "arch":
            clash = {k: v for k, v in dict(value).items() if have.get(k) != (list(v) if isinstance(v, tuple) else v)}
            if clash:
                k = next(iter(clash))
                raise InputError(where, f"--resume: the run was trained with arch {k}={have.get(k)!r}, "
                                        f"not {clash[k]!r}; leave the option out to continue it")
            continue
        if (tuple(value) if isinstance(have, tuple) else value) != have:
            raise InputError(where, f"--resume: the run was trained with {name}={have!r}, not {value!r}; "
                                    "leave the option out to continue it (only --epochs and --patience may change)")
    return dataclasses.replace(saved, **{k: given[k] for k in RESUMABLE if k in given})


# Every setting name either family knows (train() refuses others).
ALL_SETTINGS = frozenset(f.name for cls in (TipNetRecipe, SeedRecipe) for f in dataclasses.fields(cls))
