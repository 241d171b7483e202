"""A take recorded under conditions unlike the training study: TipNet says so (unfamiliar frames,
larger sigma) instead of answering with its usual confidence."""

from __future__ import annotations

import pytest


@pytest.mark.slow
def test_a_much_brighter_room_is_flagged_unfamiliar_and_widens_sigma(tmp_path, tmp_path_factory, tiny_study):
    """The training study's own takes as recorded, and its first take again in a room four times
    brighter than any the training study drew (the same build, servo programme and load: only the
    light differs).
    A take of a new build is not used as the familiar case: with three training builds, how novel a
    fourth looks is a matter of luck, and the test was at the mercy of it."""
    from deploy_helpers import INPUT, prepared_dataset, trained_tipnet

    from tipsense.learn.evaluate import predict_dataset
    from tipsense.learn.metrics import prediction_metrics
    from tipsense.prepare.build import prepare_dataset
    from tipsense.sim.study import simulate_study

    run = trained_tipnet(tmp_path_factory, tiny_study)
    bright = simulate_study(tmp_path / "bright" / "study", trajectories=1, seconds=6.0, marker=True, seed=0,
                            size=(160, 120), progress=False, look={"ambient": 4.0})
    prepare_dataset(bright, tmp_path / "bright" / "dataset", size=INPUT, progress=False, threads=1)
    results = {}
    for name, dataset in (("as_drawn", prepared_dataset(tmp_path_factory, tiny_study)),
                          ("bright", tmp_path / "bright" / "dataset")):
        m = prediction_metrics(predict_dataset(run, dataset, split="all"), split="all")
        v = m["validity"]
        results[name] = {"unfamiliar": v["by_reason"].get("unfamiliar", 0) / v["frames"],
                         "sigma_x": m["uncertainty"]["mean_sigma_mm"]["x"]}
    print(results)
    assert results["as_drawn"]["unfamiliar"] < 0.1, results
    assert results["bright"]["unfamiliar"] > 0.5, results
    assert results["bright"]["sigma_x"] > 1.2 * results["as_drawn"]["sigma_x"], results
