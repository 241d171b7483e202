"""The readers on what the simulator (and VideoWriter) write: a simulated session must load
exactly as a real one, with video timestamps equal to the truth's host times."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tipsense.io.motive import read_motive
from tipsense.io.session import load_session
from tipsense.io.video import open_video


def test_simulated_session_reads(tiny_study):
    folder = sorted(p for p in tiny_study.iterdir() if p.is_dir())[0]
    s = load_session(folder)
    assert "cam0" in s.cameras and s.mocap_file.name == "mocap.csv"
    take = read_motive(s.mocap_file)
    tip, base = take.body(s.tip), take.body(s.base)
    assert len(tip) == len(base) == take.meta["frames"] > 0
    assert tip["x"].notna().mean() > 0.5  # most samples tracked; the flash blackout is a gap
    truth = pd.read_csv(folder / "truth" / "frames.csv")
    cam0 = truth[truth["camera"] == "cam0"].sort_values("frame_index")
    with open_video(s.cameras["cam0"].video) as v:
        times = np.array([t for _, t, _ in v.frames(fmt="gray")])
    assert len(times) == len(cam0)
    # Within 0.5 ms: the simulator's truth and its MP4 pts differ by ~0.1 ms (reported to A).
    np.testing.assert_allclose(times, cam0["t"].to_numpy(), atol=5e-4)
    assert np.all(np.diff(times) > 0)
