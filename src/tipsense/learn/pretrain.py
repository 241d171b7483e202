"""TipNet's image path pretrained: vision first over every labelled frame of a dataset (a twin corpus
of many builds, say), saved as a safetensors file that a run starts from instead of a random
initialisation (``TipNetRecipe.image_path_init``, ``tipsense train --image-path-init``). tipsense
ships one such file, which a new run starts from by default ("twin").

On a study a lab records (30 takes, a third of them loaded), 18 training takes show the camera
few contacts and pushes; a corpus of other builds shows it many. Vision first still runs on the
study from the pretrained weights, so the image path ends up fitted to the study's own rig
(docs/experiments.md, 2026-12-25: "Where mixed-1 and mixed-2 are lost, and an image path
pretrained on a twin corpus").
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from ..data import sequences as S
from ..errors import InputError
from ..models import build_model
from .batching import Batcher, statistics
from .loop import progress_bar
from .perturb import window_light_jitter
from .recipe import TipNetRecipe, arch_options
from .vision_first import pretrain_vision

# What is pretrained: what vision first fits (tipsense.learn.vision_first.vision_parameters), the
# trunk's BatchNorm statistics included; the spatial head of the default ("flat") has no weights.
PRETRAINED_PARTS = ("trunk.", "camera_only_head.")
# The weights tipsense ships (recipe image_path_init "twin"): the default's image path pretrained on
# a twin corpus of 192 takes over 24 builds whose seeds no benchmark study uses, for the 120x90 luma
# of a 480x360 camera and two cameras. benchmarks/twin_image_path.py rebuilds it (docs/models.md).
TWIN_IMAGE_PATH = Path(__file__).with_name("pretrained") / "twin_image_path.safetensors"


def pretrain_image_path(dataset, out, *, epochs: int = 6, seed: int = 0, recipe: TipNetRecipe | None = None,
                        progress: bool = False) -> dict[str, Any]:
    """Fit ``recipe``'s (default: a new run's) image path to every labelled frame of every take of
    ``dataset`` and write its weights to ``out`` (written whole or not at all). Returns a summary:
    takes, frames, each epoch's standardised train MSE."""
    out = Path(out)
    if out.exists():
        raise InputError(out, "exists: pretrain writes a new weights file (remove it or choose another --out)")
    recipe = recipe or TipNetRecipe()
    seq = S.open_sequences(dataset, recipe.cameras)
    # the servo does not reach the image path; it is read only for a dataset that has it
    recipe = dataclasses.replace(recipe, seed=seed, servo=seq.has_servo)
    takes = [seq.takes[t] for t in seq.trajectories]
    masks = [np.ones(len(tk.t), bool) for tk in takes]
    torch.manual_seed(seed)
    # from a random start whatever the recipe's image_path_init: this is what makes such weights
    net = build_model("tipnet", outputs=3, input_size=seq.luma_size, **arch_options(recipe))
    net.set_statistics(**statistics(seq, takes, masks, net.servo_history))
    net.channels_last()
    batcher = Batcher(seq, takes, masks, torch.device("cpu"), net.servo_history)
    jitter = window_light_jitter(recipe.jitter, np.random.default_rng([seed, 7, 0]))
    with progress_bar(progress, transient=True) as bar:
        task = bar.add_task("  frames (pretraining the image path)", total=None)
        losses = pretrain_vision(net, batcher, epochs=epochs, batch=recipe.vision_first_batch,
                                 lr=recipe.vision_first_lr, seed=seed, jitter=jitter, progress=bar, task=task)
    weights = {k: v.contiguous() for k, v in net.state_dict().items() if k.startswith(PRETRAINED_PARTS)}
    summary = {"dataset": str(Path(dataset).resolve()), "fingerprint": seq.fingerprint, "takes": len(takes),
               "frames": int(sum(tk.ok.sum() for tk in takes)), "epochs": epochs, "seed": seed,
               "luma_size": list(seq.luma_size), "cameras": list(recipe.cameras), "train_mse": losses}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    save_file(weights, str(tmp), metadata={"tipsense": json.dumps(summary)})
    tmp.replace(out)
    return summary


def image_path_file(init: str) -> Path | None:
    """The weights file a recipe's ``image_path_init`` names: the shipped one for "twin", none for
    "random", else the path given."""
    return {"twin": TWIN_IMAGE_PATH, "random": None}.get(init, Path(init))


def load_image_path(net, path) -> dict[str, Any]:
    """Put the image path saved at ``path`` into ``net`` (a new TipNet); an error naming the file
    when it is not a TipNet image path whose trunk has this shape. The trunk's convolutions fit any
    input size and camera count, the camera-only head only the ones it was pretrained for: it is
    loaded where it fits and left random where it does not. Returns what model.json records of it
    (the file, its sha256 and the parts loaded)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image path weights not found (write them with `tipsense pretrain`)")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise InputError(path, f"not a safetensors file ({e})") from None
    foreign = sorted(k for k in state if not k.startswith(PRETRAINED_PARTS))
    if foreign or not any(k.startswith("trunk.") for k in state):
        raise InputError(path, f"not a TipNet image path (holds {foreign[0] if foreign else 'no trunk'!r})")
    own = net.state_dict()

    def fits(k: str) -> bool:
        return k in own and k in state and own[k].shape == state[k].shape

    trunk = sorted({k for k in (*own, *state) if k.startswith("trunk.")})  # the net's and the file's
    wrong = next((k for k in trunk if not fits(k)), None)
    if wrong is not None:
        have = f"shape {tuple(own[wrong].shape)}" if wrong in own else "no such tensor"
        saved = f"{tuple(state[wrong].shape)}" if wrong in state else "missing"
        raise InputError(path, f"{wrong} is {saved} there, this TipNet has {have}: pretrained for another trunk "
                               "(start from --image-path-init random, or pretrain this one)")
    head = [k for k in state if k.startswith("camera_only_head.")]
    parts = ["trunk"] + (["camera_only_head"] if head and all(fits(k) for k in head) else [])
    net.load_state_dict({k: v for k, v in state.items() if k.split(".", 1)[0] in parts}, strict=False)
    return {"path": str(path.resolve()), "sha256": file_sha256(path), "parts": parts}


def file_sha256(path) -> str:
    """The sha256 of a weights file, as model.json records it."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def pretrained_summary(path) -> dict[str, Any]:
    """What ``pretrain_image_path`` recorded in a weights file's metadata (corpus, takes, sizes, losses)."""
    with safe_open(str(path), "pt") as f:
        return json.loads(f.metadata()["tipsense"])
