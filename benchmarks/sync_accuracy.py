"""Clock-sync accuracy of `prepare` against the simulator's truth, per take of one study.

Prepares a simulated study (one with truth/truth.json in each take, as `tipsense simulate`
writes) into a temporary folder, or into --out, and prints each take's recovered mocap-to-host
offset error (ms, prepare's `sessions.<take>.sync.truth_error_ms`) with the sync method used, then
one JSON line last: the largest |error| and how many takes lie within the target (2 ms, issue 9).

    .venv/bin/python benchmarks/sync_accuracy.py STUDY [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

TARGET_MS = 2.0


def take_errors(info: dict) -> dict[str, tuple[float | None, str]]:
    """(error ms or None where the take has no truth, method) per take of a prepared info.json."""
    out = {}
    for sid, s in info["sessions"].items():
        sync = s.get("sync", s)
        out[sid] = (s.get("truth_error_ms", sync.get("truth_error_ms")), str(sync.get("method")))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, help="simulated study folder (takes with truth/)")
    ap.add_argument("--out", type=Path, help="keep the prepared dataset here (must not exist)")
    ap.add_argument("--size", default="64x48", help="cache size WxH (sync does not depend on it)")
    args = ap.parse_args()
    from tipsense.prepare.build import prepare_dataset

    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "ds"
        prepare_dataset([args.study], out, size=(w, h), progress=False)
        info = json.loads((out / "meta" / "info.json").read_text(encoding="utf-8"))
    errs = take_errors(info)
    for sid, (e, method) in errs.items():
        print(f"{sid}: {'no truth' if e is None else f'{e:+.1f} ms'} ({method})")
    known = [abs(e) for e, _ in errs.values() if e is not None]
    if not known:
        sys.exit(f"{args.study}: no take has truth/truth.json; nothing to compare with")
    print(json.dumps({"study": str(args.study), "takes": len(known), "max_abs_error_ms": round(max(known), 2),
                      "within_2ms": sum(e <= TARGET_MS for e in known),
                      "errors_ms": {sid: None if e is None else round(e, 2) for sid, (e, _) in errs.items()}}))


if __name__ == "__main__":
    main()
