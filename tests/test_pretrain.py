"""A run that starts from a pretrained image path: `tipsense pretrain` writes the weights, `train
--image-path-init` starts from them and records which, and weights of another shape are refused
with the file named."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from tipsense.cli import app
from tipsense.errors import InputError
from tipsense.learn.pretrain import PRETRAINED_PARTS, load_image_path
from tipsense.models import build_model

LUMA = (40, 30)  # the tiny study's luma cache (160x120 reduced by 4)


def _error_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, output
    return lines[0]


@pytest.mark.slow
def test_pretrain_writes_an_image_path_a_run_starts_from(tmp_path, tmp_path_factory, tiny_study):
    from deploy_helpers import prepared_dataset

    data = prepared_dataset(tmp_path_factory, tiny_study)
    weights = tmp_path / "pretrained" / "image_path.safetensors"
    r = CliRunner().invoke(app, ["pretrain", str(data), "--out", str(weights), "--epochs", "1", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output.strip().splitlines()[-1])
    assert summary["takes"] == 3 and summary["frames"] > 100 and len(summary["train_mse"]) == 1

    # the file holds the image path alone, and a new TipNet of the same shape takes all of it
    state = load_file(str(weights))
    assert state and all(k.startswith(PRETRAINED_PARTS) for k in state)
    assert any(k.startswith("camera_only_head.") for k in state)
    net = build_model("tipnet", input_size=LUMA)
    load_image_path(net, weights)
    for k, v in state.items():
        assert torch.equal(net.state_dict()[k], v), k

    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(data), "--out", str(run), "--image-path-init", str(weights),
                                 "--epochs", "1", "--split", "frame"])
    assert r.exit_code == 0, r.output
    meta = json.loads((run / "model.json").read_text())
    assert meta["recipe"]["image_path_init"] == str(weights)
    assert meta["image_path_init"]["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()

    # a weights file is never overwritten
    r = CliRunner().invoke(app, ["pretrain", str(data), "--out", str(weights), "--epochs", "1"])
    assert r.exit_code != 0 and str(weights) in _error_line(r.output)


def test_an_image_path_of_another_shape_is_refused_naming_the_file(tmp_path):
    other = build_model("tipnet", input_size=(64, 48))  # another luma size: the head reads another map
    wrong_size = tmp_path / "other_size.safetensors"
    save_file({k: v.contiguous() for k, v in other.state_dict().items() if k.startswith(PRETRAINED_PARTS)},
              str(wrong_size))
    seed_net = tmp_path / "simplecnn.safetensors"
    save_file({k: v.contiguous() for k, v in build_model("simplecnn").state_dict().items()}, str(seed_net))
    not_weights = tmp_path / "notes.safetensors"
    not_weights.write_text("not a tensor file")

    for path, says in ((wrong_size, "camera_only_head.0.weight"), (seed_net, "not a TipNet image path"),
                       (not_weights, "not a safetensors file"), (tmp_path / "missing.safetensors", "not found")):
        net = build_model("tipnet", input_size=LUMA)
        before = {k: v.clone() for k, v in net.state_dict().items()}
        with pytest.raises(InputError) as e:
            load_image_path(net, path)
        assert str(path) in str(e.value) and says in str(e.value), str(e.value)
        # nothing was loaded halfway
        assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
