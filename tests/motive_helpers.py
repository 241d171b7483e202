"""One comparison of two parsed Motive takes, for the reader's tests and its fuzz tests."""

from __future__ import annotations

import numpy as np


def assert_same_take(a, b, *, atol: float = 1e-9, rtol: float = 1e-7) -> None:
    """Same bodies and markers, in the same order, with the same samples (``atol=rtol=0``: bit for
    bit, NaN matching NaN)."""
    for kind in ("rigid_bodies", "rigid_body_markers", "markers"):
        da, db = getattr(a, kind), getattr(b, kind)
        assert list(da) == list(db)
        for name in da:
            for col in ("frame", "t", "x", "y", "z", "qx", "qy", "qz", "qw"):
                if col in da[name]:
                    np.testing.assert_allclose(da[name][col].to_numpy(), db[name][col].to_numpy(),
                                               atol=atol, rtol=rtol, err_msg=f"{name}.{col}")
