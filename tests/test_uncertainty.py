"""learn/uncertainty: the fits recover a known sigma scale and a known coasting growth from
synthetic residuals, the prior pulls a temperature toward 1 as it says, and ``calibrate`` on a
real (untrained, fixed-seed) TipNet over a small dataset sets the model's buffers to the figures
it reports, and gives the same model when run again."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_dataset import write_synthetic_dataset

from tipsense.data import sequences as S
from tipsense.data.validity import COAST_FRAMES
from tipsense.learn import uncertainty as U
from tipsense.models import build_model


@pytest.mark.parametrize("scale", [0.3, 1.0, 3.7])
def test_fit_scale_recovers_the_factor_the_errors_were_drawn_with(scale):
    rng = np.random.default_rng(int(scale * 10))
    sigma = rng.uniform(0.5, 4.0, 20000)  # each frame its own claimed sigma
    error = rng.normal(0.0, scale * sigma)  # the truth: sigma is off by `scale`
    z = np.abs(error) / sigma
    assert U._fit_scale(z) == pytest.approx(scale, rel=0.03)
    # non-finite ratios (sigma 0, a NaN label) are left out, not fitted
    assert U._fit_scale(np.r_[z, np.inf, np.nan]) == pytest.approx(U._fit_scale(z), rel=1e-12)


def test_fit_scale_without_any_sample_keeps_the_heads_own_scale():
    assert U._fit_scale(np.array([np.nan, np.inf])) == 1.0


@pytest.mark.parametrize("growth", [0.0, 0.08, 0.3])
def test_fit_growth_recovers_how_fast_the_error_grew_while_coasting(growth):
    rng = np.random.default_rng(int(growth * 100))
    run = rng.integers(1, COAST_FRAMES + 1, 30000)
    error = rng.normal(0.0, 1.0 + growth * run)  # sigma 1 grown by (1 + g run): the model's coasting law
    assert U._fit_growth(np.abs(error), run) == pytest.approx(growth, abs=0.015)


def test_fit_growth_caps_the_run_at_the_coasting_limit():
    # runs longer than COAST_FRAMES are reset, not grown further: a run of 100 counts as COAST_FRAMES
    rng = np.random.default_rng(5)
    error = rng.normal(0.0, 1.0 + 0.2 * COAST_FRAMES, 20000)
    assert U._fit_growth(np.abs(error), np.full(20000, 100)) == pytest.approx(0.2, abs=0.015)
    assert U._fit_growth(np.array([np.nan]), np.array([3])) == 0.1  # nothing to fit: the default


def test_shrink_is_the_validation_temperature_pulled_toward_one():
    t = np.array([0.2, 1.0, 5.0])
    assert np.allclose(U._shrink(t, 0), 1.0)  # no validation take: the head's own scale
    assert np.allclose(U._shrink(t, 10**9), t, rtol=1e-6)  # many takes: what they say
    two = U._shrink(t, 2)
    np.testing.assert_allclose(two, np.sqrt((2 * t**2 + U.TEMPERATURE_PRIOR_TAKES) / (2 + U.TEMPERATURE_PRIOR_TAKES)))
    assert two[0] > t[0] and two[1] == pytest.approx(1.0) and two[2] < t[2]


def test_drop_plan_drops_runs_no_longer_than_the_coasting_limit():
    plan = U._drop_plan(2000, np.random.default_rng(3))
    runs = [len(r) for r in np.split(plan, np.flatnonzero(np.diff(plan.astype(int))) + 1) if r[0]]
    assert len(runs) >= 2000 // 90 and max(runs) <= COAST_FRAMES and min(runs) >= 1
    assert U._runs(np.array([0, 1, 1, 0, 1], bool)).tolist() == [0, 1, 2, 0, 1]


# ------------------------------------------------------------------ calibrate, end to end

LUMA = (16, 12)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    ds = write_synthetic_dataset(tmp_path_factory.mktemp("unc") / "ds", trajectories=4, frames=60, luma_size=LUMA,
                                 cameras=("cam0",), servo=False)
    seq = S.open_sequences(ds, cameras=("cam0",))
    takes = [seq.takes[k] for k in sorted(seq.takes)]
    parts = {"train": ["s000", "s001"], "val": ["s002"], "test": ["s003"]}
    masks = {p: [np.full(len(tk.t), tk.id in ids) for tk in takes] for p, ids in parts.items()}
    torch.manual_seed(0)
    net = build_model("tipnet", input_size=LUMA, cameras=1, servo=False, orientation=False).eval()
    xyz = np.concatenate([tk.xyz for tk in takes])
    px = np.asarray(seq.luma, np.float64) / 255.0
    net.set_statistics(image_mean=px.mean(), image_std=px.std(), target_mean=xyz.mean(0).tolist(),
                       target_std=xyz.std(0).tolist())
    return net, seq, takes, masks


def test_calibrate_sets_the_buffers_it_reports_and_is_repeatable(setup):
    net, seq, takes, masks = setup
    validity, report = U.calibrate(net, seq, takes, masks, torch.device("cpu"), seed=0)
    t_pos = np.array(report["position_temperature"])
    assert t_pos.shape == (3,) and (t_pos > 0).all()
    np.testing.assert_allclose(net.sigma_scale.numpy(), net.target_std.numpy() * t_pos, rtol=1e-5)
    assert report["novelty_limit"] == validity.novelty_limit >= U.NOVELTY_FLOOR
    # the graph drops frames at the drop limit, a few times the limit that flags them
    assert report["novelty_drop"] == validity.novelty_drop == pytest.approx(float(net.novelty_drop), rel=1e-6)
    assert validity.novelty_drop == pytest.approx(U.NOVELTY_DROP * validity.novelty_limit)
    assert validity.coasting.growth == report["coasting_growth"] >= U.COAST_GROWTH_FLOOR
    assert validity.coasting.max_frames == COAST_FRAMES
    val = takes[2]
    assert 0 < report["validation_frames"] <= int(val.ok.sum())
    assert set(report["validation_coverage"]) == {"68", "95"}
    # the temperatures were chosen so the validation frames are covered about as often as claimed,
    # within what one take and a log grid allow (before the prior's pull toward 1)
    assert 0.3 <= report["validation_coverage"]["95"] <= 1.0
    # calibrating again starts from the raw head: the same figures and buffers
    buffers = {k: v.clone() for k, v in net.state_dict().items()}
    validity2, report2 = U.calibrate(net, seq, takes, masks, torch.device("cpu"), seed=0)
    assert report2 == report and validity2 == validity
    for k, v in net.state_dict().items():
        torch.testing.assert_close(v, buffers[k], rtol=0, atol=0, msg=k)


def test_run_take_reads_an_unfamiliar_frame_and_drops_one_beyond_the_drop_limit(setup):
    """Evaluation's live-like run: a frame above the novelty limit is flagged `unfamiliar` and its
    sigma widened by sqrt(novelty / limit) but still read (the same estimate as with no limits);
    beyond the drop limit it is not read, so the run of unread frames grows from it."""
    from dataclasses import replace

    net, seq, takes, masks = setup
    validity, _ = U.calibrate(net, seq, takes, masks, torch.device("cpu"), seed=0)
    tk = takes[3]
    U._set_drop(net, 1e30)
    free = U.run_take(net, seq, tk, torch.device("cpu"), replace(validity, novelty_limit=float("inf"), novelty_drop=float("inf")))
    nov = free.novelty[free.valid]
    limit, drop = (float(np.quantile(nov, q)) for q in (0.3, 0.7))
    U._set_drop(net, drop)
    got = U.run_take(net, seq, tk, torch.device("cpu"), replace(validity, novelty_limit=limit, novelty_drop=drop))
    checked = free.valid  # the cheap checks passed
    read = checked & (free.novelty <= drop)
    between = read & (free.novelty > limit)
    assert between.sum() > 3 and (checked & ~read).sum() > 3
    assert (got.reason[checked & (free.novelty > limit)] == "unfamiliar").all()
    assert (got.reason[checked & (free.novelty <= limit)] == "").all()
    assert (got.run[between] == 0).all() and (got.run[checked & ~read] >= 1).all()
    # the flag limit changes only the flags and the widening, not what the network reads
    only_drop = U.run_take(net, seq, tk, torch.device("cpu"), replace(validity, novelty_limit=float("inf"),
                                                                      novelty_drop=drop))
    np.testing.assert_allclose(got.pos, only_drop.pos, rtol=1e-6, atol=1e-6)
    widen = np.where(between, np.sqrt(np.maximum(free.novelty / limit, 1.0)), 1.0)
    np.testing.assert_allclose(got.sigma_mm, only_drop.sigma_mm * widen[:, None], rtol=1e-5)
    assert np.abs(got.pos[checked & ~read] - free.pos[checked & ~read]).max() > 1e-4  # dropped: the no-image vector
    U._set_drop(net, validity.novelty_drop)
