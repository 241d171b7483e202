"""Knowing when not to trust a frame: each reason the estimator gives, coasting through invalid
frames with growing sigma, and the reset after a long run of them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tipsense.data.validity import FrameChecks, Validity, check_frames, check_moment, check_take, fit_checks
from tipsense.deploy.estimator import TipEstimator
from tipsense.models import load_model, save_model

H, W = 30, 40


def _textured(seed: int, n: int = 1) -> np.ndarray:
    """Grey frames like the tube's: dark ring, brighter base, sensor noise (never two alike)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    base = 40 + 60 * np.exp(-((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / 60.0)
    return (base + rng.normal(0, 4, (n, H, W))).clip(0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def tipnet(tmp_path_factory):
    from deploy_helpers import make_tipnet_folder

    run = tmp_path_factory.mktemp("validity") / "run"
    make_tipnet_folder(run, _textured(0, 64))
    meta = json.loads((run / "model.json").read_text())
    meta["validity"] = {"checks": fit_checks(_textured(1, 200)).to_json(), "novelty_limit": None,
                        "coasting": {"max_frames": 4, "growth": 0.25}}
    (run / "model.json").write_text(json.dumps(meta))
    return run


def test_fitted_checks_pass_training_like_frames_and_name_each_failure():
    checks = fit_checks(_textured(1, 200))
    good = np.stack([_textured(2, 2), _textured(3, 2)], axis=1)  # (2 frames, 2 cameras, H, W)
    assert check_frames(good, None, checks).tolist() == ["", ""]
    flash = good.copy()
    flash[0, 1] = 255  # one camera sees the sync flash
    clipped = good.copy()
    clipped[1, 0, :8] = 255  # a quarter of the frame clipped: a lamp in view, not a flash
    assert check_frames(flash, None, checks).tolist() == ["flash", ""]
    assert check_frames(clipped, None, checks).tolist() == ["", "saturated"]
    dark = good.copy()
    dark[0] = 3
    flat = good.copy()
    flat[1, 1] = 128  # one grey value: a broken stream, neither dark nor bright
    assert check_frames(dark, None, checks).tolist() == ["dark", ""]
    assert check_frames(flat, None, checks).tolist() == ["", "corrupt"]
    take = np.concatenate([good, good[1:]])  # the last frame repeats its predecessor bit for bit
    assert check_take(take, checks).tolist() == ["", "", "frozen"]
    # the live path's one-moment check gives the same answers (both cameras, in the same order)
    for batch in (flash, clipped, dark, flat, good):
        for k in range(len(batch)):
            assert (check_moment(batch[k], None, checks)[0] or "") == check_frames(batch[k:k + 1], None, checks)[0]
    assert check_moment(take[2], take[1], checks)[0] == "frozen" and check_moment(take[1], take[0], checks)[0] is None


def test_estimator_flags_each_reason_and_coasts_with_growing_sigma(tipnet):
    frames = [(_textured(10 + k), _textured(50 + k)) for k in range(12)]
    with TipEstimator.load(tipnet) as est:
        good = [est.estimate((a[0], b[0]), servo_deg=20.0) for a, b in frames[:3]]
        assert all(e.valid and e.reason is None and e.coasting == 0 for e in good)
        assert all(min(e.sigma_mm) > 0 and e.sigma_deg > 0 for e in good)
        white = np.full((H, W), 255, np.uint8)
        e_flash = est.estimate((white, frames[3][1][0]), servo_deg=20.0)
        e_dark = est.estimate((np.full((H, W), 2, np.uint8), frames[4][1][0]), servo_deg=20.0)
        e_corrupt = est.estimate((None, frames[5][1][0]), servo_deg=20.0)
        assert [(e.valid, e.reason, e.coasting) for e in (e_flash, e_dark, e_corrupt)] == [
            (False, "flash", 1), (False, "dark", 2), (False, "corrupt", 3)]
        # coasting: sigma grows with the run (growth 0.25 per frame from model.json)
        for e, k in ((e_flash, 1), (e_dark, 2), (e_corrupt, 3)):
            assert np.allclose(np.array(e.sigma_mm) / (1 + 0.25 * k), np.array(e_flash.sigma_mm) / 1.25, rtol=1e-4)
        # the next good frame is valid again, and the frames before the run are its past
        back = est.estimate((frames[6][0][0], frames[6][1][0]), servo_deg=20.0)
        assert back.valid and back.coasting == 0
        frozen = est.estimate((frames[6][0][0], frames[6][1][0]), servo_deg=20.0)
        assert (frozen.valid, frozen.reason) == (False, "frozen")
        unpaired = est.estimate((frames[7][0][0], frames[7][1][0]), servo_deg=20.0, valid=False, reason="unpaired")
        caller = est.estimate((frames[8][0][0], frames[8][1][0]), servo_deg=20.0, valid=False)
        assert (unpaired.reason, caller.reason) == ("unpaired", "caller")


def test_invalid_frames_leave_the_state_alone_until_a_long_run_resets_it(tipnet):
    """Through a short run the past is kept (the same good frame after it answers as if the run had
    not happened); after more than max_frames (4) invalid frames in a row the state is zero."""
    a = [(_textured(100 + k)[0], _textured(200 + k)[0]) for k in range(4)]
    white = np.full((H, W), 255, np.uint8)
    with TipEstimator.load(tipnet) as est:
        for pair in a[:3]:
            est.estimate(pair, servo_deg=30.0)
        straight = est.estimate(a[3], servo_deg=30.0)
        est.reset()
        for pair in a[:3]:
            est.estimate(pair, servo_deg=30.0)
        for _ in range(3):
            assert est.estimate((white, white), servo_deg=30.0).reason == "flash"
        after_short = est.estimate(a[3], servo_deg=30.0)
        np.testing.assert_allclose(after_short.xyz, straight.xyz, atol=1e-5)
        est.reset()
        fresh = est.estimate(a[3], servo_deg=30.0)  # what a zero state gives for this frame
        est.reset()
        for pair in a[:3]:
            est.estimate(pair, servo_deg=30.0)
        runs = [est.estimate((white, white), servo_deg=30.0) for _ in range(7)]
        assert [e.coasting for e in runs] == [1, 2, 3, 4, 5, 6, 7]
        # from the 6th on the state is zero and the growth has stopped at max_frames: equal sigmas
        assert runs[-1].sigma_mm == runs[-2].sigma_mm and runs[-2].sigma_mm != runs[3].sigma_mm
        after_long = est.estimate(a[3], servo_deg=30.0)
        np.testing.assert_allclose(after_long.xyz, fresh.xyz, atol=1e-5)
        assert np.abs(after_long.xyz - straight.xyz).max() > 1e-4


def test_an_unfamiliar_frame_is_flagged_and_widened_and_beyond_the_drop_limit_updates_nothing(tipnet, tmp_path):
    """Both novelty limits live in model.json and the drop limit in the graph too. Above the first
    the estimate is flagged unfamiliar and its sigma widened by sqrt(novelty / limit), but the
    network still reads the frame; above the drop limit the state is kept, exactly as for a flash."""
    model, meta = load_model(tipnet)
    pairs = [(_textured(300 + k)[0], _textured(400 + k)[0]) for k in range(3)]
    with TipEstimator.load(tipnet) as est:
        nov = []
        for p in pairs:
            est.reset()
            nov.append(est.estimate(p, servo_deg=10.0).novelty)
    # halfway between neighbours: a limit equal to a frame's novelty would leave that frame to the
    # last bit of each backend's arithmetic (ONNX Runtime's differs from PyTorch's)
    low = sorted(nov)
    limit, drop = float((low[0] + low[1]) / 2), float((low[1] + low[2]) / 2)
    folders = {}
    for name, (lim, drp) in {"loose": (None, None), "strict": (limit, drop)}.items():
        with torch.no_grad():
            model.novelty_drop.fill_(1e30 if drp is None else drp)
        folders[name] = tmp_path / name
        folders[name].mkdir()
        meta["validity"].update(novelty_limit=lim, novelty_drop=drp)
        save_model(folders[name], model, {k: v for k, v in meta.items() if k != "schema"})
    for backend in ("torch", "onnxruntime"):
        got = {}
        for name, folder in folders.items():
            with TipEstimator.load(folder, backend=backend) as est:
                got[name] = []
                for p in pairs:
                    est.reset()
                    got[name].append(est.estimate(p, servo_deg=10.0))
        assert all(e.valid and e.coasting == 0 for e in got["loose"]), backend
        assert [e.reason == "unfamiliar" for e in got["strict"]] == [n > limit for n in nov], backend
        assert [e.coasting for e in got["strict"]] == [int(n > drop) for n in nov], backend  # not read: coasting
        for n, strict, loose in zip(nov, got["strict"], got["loose"]):
            if limit < n <= drop:  # read, flagged, widened; the same estimate as without the limits
                np.testing.assert_allclose(strict.xyz, loose.xyz, rtol=1e-6, atol=1e-6)
                np.testing.assert_allclose(strict.sigma_mm, np.multiply(loose.sigma_mm, np.sqrt(n / limit)), rtol=1e-5)
            if n > drop:  # the image features replaced by the no-image vector: another estimate
                assert np.abs(strict.xyz - loose.xyz).max() > 1e-4, backend


def test_a_model_json_from_before_the_drop_limit_drops_at_its_one_limit():
    """A model.json written when flagging and dropping were one limit keeps doing both at it."""
    old = Validity.from_meta({"validity": {"novelty_limit": 7.0}})
    assert old.novelty_drop == 7.0 and not old.read_by_network(7.5) and old.read_by_network(6.9)
    assert Validity.from_meta({}).read_by_network(1e20)  # no limit at all: every frame read
    assert float(old.unfamiliar_scale(28.0)) == 2.0 and float(old.unfamiliar_scale(3.0)) == 1.0


def test_default_checks_apply_to_a_model_without_fitted_thresholds():
    """A model folder trained before the checks existed still flags a white frame."""
    d = FrameChecks()
    white = np.full((1, 1, H, W), 255, np.uint8)
    assert check_frames(white, None, d).tolist() == ["flash"]


def test_a_model_json_with_validity_it_cannot_use_is_a_clear_error(tipnet, tmp_path):
    """Not a TypeError traceback: the file is named and the way out given."""
    import shutil

    from tipsense.errors import InputError

    bad = tmp_path / "bad"
    shutil.copytree(tipnet, bad)
    meta = json.loads((bad / "model.json").read_text())
    meta["validity"]["checks"]["flat_std"] = 0.5  # a key no version of the checks knows
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"bad/model.json: validity: .*flat_std.*retrain"):
        TipEstimator.load(bad)
