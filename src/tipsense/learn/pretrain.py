"""TipNet's image path pretrained: vision first over every labelled frame of a dataset (a twin corpus
of many builds, say), saved as a safetensors file that a run starts from instead of a random
initialisation (``TipNetRecipe.image_path_init``, ``tipsense train --image-path-init``).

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
from safetensors import SafetensorError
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


def load_image_path(net, path) -> dict[str, str]:
    """Put the image path saved at ``path`` into ``net`` (a new TipNet); an error naming the file
    when it is not a TipNet image path of this shape. Returns what model.json records of it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image path weights not found (write them with `tipsense pretrain`)")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise InputError(path, f"not a safetensors file ({e})") from None
    foreign = sorted(k for k in state if not k.startswith(PRETRAINED_PARTS))
    if foreign or not state:
        raise InputError(path, f"not a TipNet image path (holds {foreign[0] if foreign else 'no tensor'!r})")
    own = net.state_dict()
    for k, v in state.items():
        if k not in own or own[k].shape != v.shape:
            have = "no such tensor" if k not in own else f"shape {tuple(own[k].shape)}"
            raise InputError(path, f"{k} is {tuple(v.shape)}, this TipNet has {have}: pretrained for "
                                   "another input size, camera count or trunk")
    net.load_state_dict(state, strict=False)
    return {"path": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
