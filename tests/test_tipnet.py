"""TipNet and its sequences: camera pairing, causal state, invalid frames, orientation output."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tipsense.data.sequences import _pair
from tipsense.models import build_model, rotation_from_6d
from tipsense.models.tipnet import FORMER_DEFAULT_ARCH


def _net(**kw):
    """Today's TipNet (the bare servo angle, unless told) with fixed statistics."""
    torch.manual_seed(0)
    net = build_model("tipnet", input_size=(40, 30), **{"servo_history": False, **kw}).eval()
    net.set_statistics(image_mean=0.3, image_std=0.2, target_mean=[10.0, 0.0, 90.0], target_std=[15.0, 0.5, 8.0],
                       servo_mean=60.0, servo_std=40.0)
    return net


def test_cameras_pair_within_half_a_frame_only():
    t0 = np.arange(10) / 30.0
    t1 = t0 + 0.011  # cam1 exposes 11 ms later: nearest is the same frame, within 16.7 ms
    j, ok = _pair(t0, t1, 0.5 / 30)
    assert j.tolist() == list(range(10)) and ok.all()
    t1_gap = np.delete(t1, [4, 5])  # cam1 lost two frames: frames 4 and 5 have no partner in time
    j, ok = _pair(t0, t1_gap, 0.5 / 30)
    assert ok.tolist() == [True] * 4 + [False, False] + [True] * 4
    assert (np.abs(t1_gap[j[ok]] - t0[ok]) <= 0.5 / 30).all()


@pytest.mark.parametrize("arch", [FORMER_DEFAULT_ARCH, {**FORMER_DEFAULT_ARCH, "spatial": "map"}, {"fusion": "single"}, {}],
                         ids=["softargmax", "map", "pooled", "pooled-gated"])
def test_window_forward_equals_frame_by_frame_steps(arch):
    """Training runs windows; the live estimator runs one step at a time with explicit state."""
    net = _net(**arch)
    rng = np.random.default_rng(0)
    frames = torch.from_numpy(rng.integers(0, 255, (1, 6, 2, 30, 40), dtype=np.uint8))
    servo = torch.tensor([[0.0, 10, 20, 30, 40, 50]])
    with torch.no_grad():
        w = net(frames.float() / 255.0, servo)
        h = net.initial_state()
        for k in range(6):
            pos, rot, h, sigma, sigma_deg, novelty = net.step(frames[:, k], servo[:, k:k + 1], h, torch.ones(1))
            torch.testing.assert_close(pos, w.pos[:, k], rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(rot, w.rot[:, k], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(sigma, w.sigma_mm[:, k], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(sigma_deg, w.sigma_deg[:, k], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(novelty, w.novelty[:, k], rtol=1e-5, atol=1e-5)
            assert (sigma > 0).all() and (sigma_deg > 0).all()
    torch.testing.assert_close(h, w.state)


def test_the_gate_moves_the_estimate_to_the_camera_on_used_frames_only():
    """fusion "gated": an open gate gives the camera-only estimate; a frame not used (a flash) keeps
    the fused one, whatever the gate says, since its image tells nothing."""
    net = _net()
    rng = np.random.default_rng(3)
    x = torch.from_numpy(rng.random((1, 3, 2, 30, 40), dtype=np.float32))
    servo = torch.tensor([[5.0, 25, 45]])
    valid = torch.tensor([[True, False, True]])
    with torch.no_grad():
        net.gate[-1].weight.zero_()
        net.gate[-1].bias.fill_(30.0)  # sigmoid = 1: all the way to the camera
        out = net(x, servo, valid)
        fused, camera = out.experts[0, :, 0], out.experts[0, :, 1]
        pos_std = (out.pos[0] - net.target_mean) / net.target_std
        torch.testing.assert_close(pos_std[[0, 2]], camera[[0, 2]], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(pos_std[1], fused[1], rtol=1e-5, atol=1e-5)
        net.gate[-1].bias.fill_(-30.0)  # shut: the fused estimate everywhere
        shut = net(x, servo, valid)
        torch.testing.assert_close((shut.pos[0] - net.target_mean) / net.target_std, shut.experts[0, :, 0],
                                   rtol=1e-5, atol=1e-5)


def test_invalid_frame_leaves_the_state_alone_and_the_past_matters():
    net = _net()
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.random((1, 4, 2, 30, 40), dtype=np.float32))
    servo = torch.tensor([[5.0, 15, 25, 35]])
    with torch.no_grad():
        h_all = net(x, servo, torch.tensor([[True, True, False, True]])).state
        h_skip = net(x[:, [0, 1, 3]], servo[:, [0, 1, 3]]).state
        torch.testing.assert_close(h_all, h_skip)  # the invalid frame was not fed as if valid
        p_a = net(x[:, 1:], servo[:, 1:]).pos
        p_b = net(x, servo).pos
    assert not torch.allclose(p_a[:, -1], p_b[:, -1])  # a GRU model remembers the earlier frame


def test_an_invalid_frame_coasts_on_the_no_image_vector_whatever_its_pixels():
    """A flash frame's pixels must not reach the estimate: only the held state and the servo do."""
    net = _net()
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.random((1, 3, 2, 30, 40), dtype=np.float32))
    flashed = x.clone()
    flashed[:, 2] = 1.0  # the last frame all white
    valid = torch.tensor([[True, True, False]])
    with torch.no_grad():
        a, b = net(x, torch.tensor([[5.0, 6, 7]]), valid), net(flashed, torch.tensor([[5.0, 6, 7]]), valid)
    torch.testing.assert_close(a.pos[:, 2], b.pos[:, 2])
    torch.testing.assert_close(a.sigma_mm[:, 2], b.sigma_mm[:, 2])
    assert a.used.tolist() == [[1.0, 1.0, 0.0]] and a.run.tolist() == [1.0]


def test_a_long_run_of_unused_frames_resets_the_state_and_an_unfamiliar_frame_is_not_used():
    net = _net()
    rng = np.random.default_rng(3)
    x = torch.from_numpy(rng.random((1, 6, 2, 30, 40), dtype=np.float32))
    servo = torch.zeros(1, 6)
    valid = torch.tensor([[True, False, False, False, False, False]])
    with torch.no_grad():
        held = net(x, servo, valid, coast_limit=10)
        reset = net(x, servo, valid, coast_limit=3)
        assert held.state.abs().sum() > 0
        torch.testing.assert_close(held.state, net(x[:, :1], servo[:, :1]).state)
        assert torch.equal(reset.state, torch.zeros_like(reset.state))  # 5 invalid frames > 3
        # frames further from the training features than the limit update nothing either
        net.novelty_drop.fill_(float(held.novelty.min()) - 1.0)
        gated = net(x, servo)
    assert gated.used.sum() == 0 and torch.equal(gated.state, torch.zeros_like(gated.state))


def test_single_camera_no_servo_no_temporal_variants_run():
    for kw in ({"cameras": 1}, {"servo": False}, {"temporal": "none"}, {"orientation": False}, {"pool": 2}):
        net = _net(**kw)
        cams = net.cameras
        with torch.no_grad():
            pos, rot, h, *_ = net.step(torch.zeros(1, cams, 30, 40, dtype=torch.uint8),
                                       torch.zeros(1, 1) if net.use_servo else None, net.initial_state(), torch.ones(1))
        assert pos.shape == (1, 3) and rot.shape == (1, 3, 3) and torch.isfinite(pos).all(), kw


def test_rotation_from_6d_is_a_rotation_and_recovers_a_known_one():
    r = Rotation.from_euler("xyz", [10, -35, 60], degrees=True).as_matrix().astype(np.float32)
    six = torch.from_numpy(np.concatenate([r[:, 0] * 3.0, r[:, 1] + 0.2 * r[:, 0]]))  # scaled, skewed columns
    m = rotation_from_6d(six[None])[0].numpy()
    np.testing.assert_allclose(m, r, atol=1e-5)
    rand = rotation_from_6d(torch.randn(50, 6))
    eye = torch.eye(3).expand(50, 3, 3)
    torch.testing.assert_close(rand @ rand.transpose(1, 2), eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(rand), torch.ones(50), atol=1e-5)


def test_per_image_input_standardisation_ignores_the_rooms_light_but_novelty_still_sees_it():
    """input_norm="image": a take lit brighter and with more contrast gives the same estimate (the
    network sees each image standardised on its own), yet its novelty rises (the novelty test
    keeps each image's mean and spread); the dataset-standardised default changes its estimate."""
    rng = np.random.default_rng(5)
    x = torch.from_numpy(rng.random((1, 4, 2, 30, 40), dtype=np.float32) * 0.3 + 0.1)
    brighter = x * 2.0 + 0.2  # gain and offset on every pixel, still within 0..1
    servo = torch.full((1, 4), 30.0)
    # on the soft-argmax trunk, whose keypoints read where the pattern is, not how strong: the
    # flat map of today's trunk carries the floor under each image's spread (IMAGE_STD_FLOOR) through
    per_image, per_dataset = _net(input_norm="image", **FORMER_DEFAULT_ARCH), _net(**FORMER_DEFAULT_ARCH)
    assert per_image.novelty_size == per_image.features + 4  # mean and spread of both cameras
    with torch.no_grad():
        z = per_image.image_features(x.reshape(4, 2, 30, 40))
        per_image.novelty_mean.copy_(z.mean(0))
        per_image.novelty_scale.copy_(1.0 / (z.std(0) + 1e-3))
        a, b = per_image(x, servo), per_image(brighter, servo)
        torch.testing.assert_close(b.pos, a.pos, rtol=0, atol=1e-3)
        assert float(b.novelty.min()) > 10 * float(a.novelty.max())
        assert (per_dataset(brighter, servo).pos - per_dataset(x, servo).pos).abs().max() > 0.01


def _saved(tmp_path, net, arch):
    from tipsense.models import save_model

    meta = {"architecture": "tipnet", "arch": arch, "input": {"width": 40, "height": 30, "cameras": ["cam0", "cam1"]},
            "normalization": {"mean": [0.3], "std": [0.2]},
            "targets": {"names": ["x", "y", "z"], "units": "mm", "mean": [10.0, 0.0, 90.0], "std": [15.0, 0.5, 8.0]}}
    save_model(tmp_path, net, meta)
    return tmp_path


def test_a_model_json_of_the_former_default_loads_as_it_was_trained(tmp_path):
    """A folder written when the constructor's defaults were the soft-argmax trunk, the bare servo
    angle and no gate records only the options it had then; it loads as that network, not today's."""
    from tipsense.models import load_model

    old = _net(**FORMER_DEFAULT_ARCH)
    # model.json's "arch" exactly as TipNet recorded it then (no spatial, max_pools or fusion key)
    arch = {"cameras": 2, "servo": True, "temporal": "gru", "orientation": True, "widths": [16, 32, 32],
            "strides": [4, 2, 1], "keypoints": 16, "hidden": 64, "pool": 1, "stem": "patch4", "appearance": True,
            "input_norm": "dataset", "novelty_image_stats": True, "servo_history": False}
    net, _ = load_model(_saved(tmp_path, old, arch))
    assert net.options["spatial"] == "softargmax" and not net.gated and not net.servo_history
    x = torch.rand(1, 3, 2, 30, 40)
    servo = torch.tensor([[5.0, 15, 25]])
    with torch.no_grad():
        torch.testing.assert_close(net(x, servo).pos, old(x, servo).pos)
    assert build_model("tipnet", input_size=(40, 30)).options["spatial"] == "flat"  # today's default differs


def test_weights_saved_under_the_camera_heads_former_name_load(tmp_path):
    """The camera-only estimate's head was saved as ``vision_head.*``; such a folder loads under its new name."""
    from safetensors.torch import load_file, save_file

    from tipsense.models import load_model

    net = _net()
    folder = _saved(tmp_path, net, dict(net.options))
    state = load_file(str(folder / "model.safetensors"))
    renamed = {k.replace("camera_only_head.", "vision_head."): v for k, v in state.items()}
    assert any(k.startswith("vision_head.") for k in renamed)
    save_file(renamed, str(folder / "model.safetensors"))
    loaded, _ = load_model(folder)
    torch.testing.assert_close(loaded.camera_only_head[0].weight, net.camera_only_head[0].weight)
