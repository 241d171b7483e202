"""A run that starts from a pretrained image path: the one tipsense ships by default, or weights
`tipsense pretrain` writes and `train --image-path-init` names; the run records which, a trunk of
another shape is refused with the file named, and a head for another input size is left out."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from tipsense.cli import app
from tipsense.errors import InputError
from tipsense.learn.pretrain import (PRETRAINED_PARTS, TWIN_IMAGE_PATH, image_path_file, load_image_path,
                                     pretrained_summary)
from tipsense.learn.recipe import TipNetRecipe, saved_recipe, to_json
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
    assert meta["image_path_init"]["parts"] == ["trunk", "camera_only_head"]  # pretrained at this size

    # a weights file is never overwritten
    r = CliRunner().invoke(app, ["pretrain", str(data), "--out", str(weights), "--epochs", "1"])
    assert r.exit_code != 0 and str(weights) in _error_line(r.output)


def _image_path_of(net) -> dict[str, torch.Tensor]:
    return {k: v.contiguous() for k, v in net.state_dict().items() if k.startswith(PRETRAINED_PARTS)}


def test_an_image_path_for_another_trunk_or_no_image_path_is_refused_naming_the_file(tmp_path):
    wrong_trunk = tmp_path / "narrow.safetensors"
    save_file(_image_path_of(build_model("tipnet", input_size=LUMA, widths=(8, 16, 32))), str(wrong_trunk))
    seed_net = tmp_path / "simplecnn.safetensors"
    save_file({k: v.contiguous() for k, v in build_model("simplecnn").state_dict().items()}, str(seed_net))
    not_weights = tmp_path / "notes.safetensors"
    not_weights.write_text("not a tensor file")

    for path, says in ((wrong_trunk, "trunk.0.0.weight"), (seed_net, "not a TipNet image path"),
                       (not_weights, "not a safetensors file"), (tmp_path / "missing.safetensors", "not found")):
        net = build_model("tipnet", input_size=LUMA)
        before = {k: v.clone() for k, v in net.state_dict().items()}
        with pytest.raises(InputError) as e:
            load_image_path(net, path)
        assert str(path) in str(e.value) and says in str(e.value), str(e.value)
        # nothing was loaded halfway
        assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())


def test_an_image_path_for_another_input_size_gives_its_trunk_alone(tmp_path):
    # the trunk's convolutions fit any luma size; the camera-only head reads the map of its own
    other = build_model("tipnet", input_size=(64, 48))
    weights = tmp_path / "other_size.safetensors"
    save_file(_image_path_of(other), str(weights))
    net = build_model("tipnet", input_size=LUMA)
    head_before = {k: v.clone() for k, v in net.state_dict().items() if k.startswith("camera_only_head.")}
    record = load_image_path(net, weights)
    assert record["parts"] == ["trunk"]
    state = net.state_dict()
    assert all(torch.equal(state[k], v) for k, v in _image_path_of(other).items() if k.startswith("trunk."))
    assert all(torch.equal(state[k], v) for k, v in head_before.items())


def test_the_shipped_image_path_is_whole_for_the_default_at_480x360():
    # a 480x360 camera's luma is cached at 120x90: the size and the two cameras it was pretrained for
    made = pretrained_summary(TWIN_IMAGE_PATH)
    assert made["luma_size"] == [120, 90] and made["cameras"] == ["cam0", "cam1"] and made["takes"] >= 96
    net = build_model("tipnet", input_size=(120, 90))
    assert load_image_path(net, image_path_file("twin"))["parts"] == ["trunk", "camera_only_head"]
    assert image_path_file("random") is None


def test_a_default_run_starts_from_the_shipped_image_path(tmp_path_factory, tiny_study):
    from deploy_helpers import trained_tipnet

    meta = json.loads((trained_tipnet(tmp_path_factory, tiny_study) / "model.json").read_text())
    assert meta["recipe"]["image_path_init"] == "twin"
    assert meta["image_path_init"]["sha256"] == hashlib.sha256(TWIN_IMAGE_PATH.read_bytes()).hexdigest()
    assert meta["image_path_init"]["parts"] == ["trunk"]  # the tiny study's 40x30 luma: not the head's map


def test_a_run_recorded_before_the_shipped_image_path_reads_as_a_random_start(tmp_path):
    recipe = to_json(TipNetRecipe())
    del recipe["image_path_init"]
    assert saved_recipe(TipNetRecipe, {"recipe": recipe}, tmp_path).image_path_init == "random"
    assert saved_recipe(TipNetRecipe, {"recipe": to_json(TipNetRecipe())}, tmp_path).image_path_init == "twin"
