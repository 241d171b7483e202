"""Under-reach at large bends: the mean signed x error (mm, positive = beyond the truth, toward the
bend) of trained runs on their test takes, over the frames bent further than --above degrees
(issue 10 asks for it within ±1 mm above 45°), in all and per take (with its condition, and the
furthest the truth and the estimate reach in x there). Prints a line per run and take, and one
JSON line last.

    python benchmarks/under_reach.py RUN [RUN ...] [--above 45]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from tipsense.evaluate import predict_dataset


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--above", type=float, default=45.0, help="bend threshold, degrees")
    args = ap.parse_args(argv)
    rows = []
    for run in args.runs:
        df = predict_dataset(run)
        bend = df["bend_deg"].to_numpy(float)
        big = np.abs(bend) > args.above
        signed = ((df["px"] - df["x"]).to_numpy(float) * np.sign(bend))[big]
        row = {"run": run, "frames": int(big.sum()), "mean_signed_x_mm": float(signed.mean()) if big.any() else None,
               "takes": {}}
        rows.append(row)
        shown = "no frames" if row["mean_signed_x_mm"] is None else f"{row['mean_signed_x_mm']:+.2f} mm"
        print(f"{run}: {row['frames']} frames bent beyond {args.above:g}°, mean signed x error {shown}")
        for take, g in df[big].groupby("trajectory"):
            whole = df[df["trajectory"] == take]
            t = {"condition": str(g["condition"].iloc[0]) if "condition" in g else None, "frames": len(g),
                 "mean_signed_x_mm": float(((g["px"] - g["x"]) * np.sign(g["bend_deg"])).mean()),
                 "truth_x_max_mm": float(whole["x"].max()), "estimate_x_max_mm": float(whole["px"].max())}
            row["takes"][str(take)] = t
            print(f"  {take} ({t['condition']}): {t['frames']} frames, {t['mean_signed_x_mm']:+.2f} mm; x reaches "
                  f"{t['truth_x_max_mm']:.1f} mm, the estimate {t['estimate_x_max_mm']:.1f}")
    print(json.dumps({"benchmark": "under_reach", "above_deg": args.above, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
