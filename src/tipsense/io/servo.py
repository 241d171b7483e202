"""Read the servo log a rig writes beside its videos: CSV ``t, goal_deg, present_deg`` (host s, deg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError

COLUMNS = ("t", "goal_deg", "present_deg")


def read_servo(path: str | Path) -> pd.DataFrame:
    """The servo log as a DataFrame ``t, goal_deg, present_deg`` (float); InputError with line numbers."""
    path = Path(path)
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True, encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, "servo log not found") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise InputError(path, f"not a servo CSV: {e}", line=1) from None
    df.columns = [c.strip() for c in df.columns]
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)}; the header must name t, goal_deg, present_deg (found: {', '.join(df.columns)})", line=1)
    if df.empty:
        raise InputError(path, "servo log holds no rows", line=2)
    out = {}
    for k, c in enumerate(COLUMNS):
        col = df[c].str.strip()
        num = pd.to_numeric(col, errors="coerce")
        bad = num.isna() | ~np.isfinite(num.to_numpy(dtype=float, na_value=np.nan))
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise InputError(path, f"{c}: not a finite number: {col.iloc[i]!r}", line=i + 2, column=list(df.columns).index(c) + 1)
        out[c] = num.to_numpy(dtype=np.float64)
    t = out["t"]
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise InputError(path, f"t not increasing ({t[i - 1]} then {t[i]} s)", line=i + 2, column=list(df.columns).index("t") + 1)
    return pd.DataFrame(out)
