"""`tipsense run` tells a controller when not to trust an estimate: each TipNet record carries
`valid`, a `reason` and its sigma; undecodable and flash frames come out flagged; CSV columns and
the ROS 2 covariance carry the same."""

from __future__ import annotations

import math

import numpy as np

from tipsense.live import UNKNOWN_VARIANCE, pose_with_covariance


def _diagonal(cov):
    m = np.asarray(cov).reshape(6, 6)
    assert np.count_nonzero(m - np.diag(np.diag(m))) == 0  # independent axes: nothing off the diagonal
    return np.diag(m)


def test_ros2_covariance_holds_the_squared_sigmas_in_si_units():
    rec = {"t": 1.5, "frame": 3, "x": 12.0, "y": -3.0, "z": 101.0, "qx": 0.1, "qy": 0.0, "qz": 0.0,
           "qw": math.sqrt(0.99), "valid": True, "reason": None, "sigma_mm": [2.0, 0.5, 4.0], "sigma_deg": 3.0}
    pose = pose_with_covariance(rec)
    np.testing.assert_allclose(pose["position"], [0.012, -0.003, 0.101])
    assert pose["orientation"] == (0.1, 0.0, 0.0, math.sqrt(0.99))
    assert len(pose["covariance"]) == 36
    want = [0.002 ** 2, 0.0005 ** 2, 0.004 ** 2] + [math.radians(3.0) ** 2] * 3
    np.testing.assert_allclose(_diagonal(pose["covariance"]), want, rtol=1e-12)


def test_ros2_covariance_without_orientation_or_sigma_claims_nothing():
    rec = {"t": 0.0, "frame": 0, "x": 1.0, "y": 2.0, "z": 3.0, "valid": True, "reason": None,
           "sigma_mm": [1.0, 1.0, 1.0], "sigma_deg": None}
    pose = pose_with_covariance(rec)
    assert pose["orientation"] == (0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(_diagonal(pose["covariance"]), [1e-6] * 3 + [UNKNOWN_VARIANCE] * 3)
    no_sigma = pose_with_covariance({**rec, "sigma_mm": None})
    np.testing.assert_allclose(_diagonal(no_sigma["covariance"]), [UNKNOWN_VARIANCE] * 6)
