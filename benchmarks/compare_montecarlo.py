"""Two ``fccbf-jax montecarlo`` folders of the same draws compared run by run (issue 32): the largest
difference of any run's peak force per column, whether every flag agrees, and each engine's speed once
built (steps/s of the chunks after the first, as the command measured it) and their ratio.

    python -m benchmarks.compare_montecarlo DIR_A DIR_B [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def compare(a: Path, b: Path) -> dict:
    da, db = (json.loads((d / "montecarlo.json").read_text()) for d in (a, b))
    if da["spec"] != db["spec"]:
        raise SystemExit(f"{a} and {b} are not the same draws (their specs differ)")
    ra, rb = np.load(a / "montecarlo_runs.npz"), np.load(b / "montecarlo_runs.npz")
    out = {"a": str(a), "b": str(b), "n": da["n"], "engines": [da["engine"]["name"], db["engine"]["name"]],
           "columns": {}}
    for col in da["stats"]:
        pa, pb = ra[f"{col}/peak_force"], rb[f"{col}/peak_force"]
        flags = all(np.array_equal(ra[f"{col}/{k}"], rb[f"{col}/{k}"]) for k in ("diverged", "flagged"))
        ta, tb = da["engine"]["timing"][col], db["engine"]["timing"][col]
        sa, sb = ta.get("steps_per_s"), tb.get("steps_per_s")
        out["columns"][col] = {"peak_max_abs_diff_N": float(np.max(np.abs(pa - pb))), "flags_equal": bool(flags),
                               "iae_max_rel_diff": float(np.max(np.abs(ra[f"{col}/tracking_abs"] - rb[f"{col}/tracking_abs"])
                                                              / np.maximum(np.abs(rb[f"{col}/tracking_abs"]), 1e-12))),
                               "steps_per_s": [sa, sb], "ratio": None if not (sa and sb) else sa / sb,
                               "seconds": [ta["seconds"], tb["seconds"]]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    res = compare(args.a, args.b)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
