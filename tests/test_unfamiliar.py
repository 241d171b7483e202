"""A take recorded under conditions unlike the training study: TipNet says so (unfamiliar frames,
larger sigma) instead of answering with its usual confidence."""

from __future__ import annotations

import pytest


@pytest.mark.slow
def test_a_much_brighter_room_is_flagged_unfamiliar_and_widens_sigma(tmp_path, tmp_path_factory, tiny_study):
    from deploy_helpers import INPUT, trained_tipnet

    from tipsense.evaluate import predict_dataset
    from tipsense.metrics import prediction_metrics
    from tipsense.prepare.build import prepare_dataset
    from tipsense.sim.study import simulate_study

    run = trained_tipnet(tmp_path_factory, tiny_study)
    results = {}
    # the same new take twice (a seed the model never saw): as drawn, and at ambient 4 where the
    # training study draws 0..1.2
    for name, look in (("as_drawn", None), ("bright", {"ambient": 4.0})):
        sessions = simulate_study(tmp_path / name / "study", trajectories=1, seconds=3.0, seed=7, size=(160, 120),
                                  progress=False, look=look)
        prepare_dataset(sessions, tmp_path / name / "dataset", size=INPUT, progress=False, threads=1)
        m = prediction_metrics(predict_dataset(run, tmp_path / name / "dataset", split="all"), split="all")
        v = m["validity"]
        results[name] = {"unfamiliar": v["by_reason"].get("unfamiliar", 0) / v["frames"],
                         "sigma_x": m["uncertainty"]["mean_sigma_mm"]["x"]}
    print(results)
    assert results["as_drawn"]["unfamiliar"] < 0.1, results
    assert results["bright"]["unfamiliar"] > 0.5, results
    assert results["bright"]["sigma_x"] > 1.2 * results["as_drawn"]["sigma_x"], results
