"""Safety figures with their confidence (issue 32): ``fccbf-jax montecarlo`` runs of many surfaces kept as
results files, and the table the docs show, generated from them.

    python -m benchmarks.safety_runs record DIR NAME [--compare FILE.json] [--wall SECONDS]
    python -m benchmarks.safety_runs render

``record`` copies ``DIR/montecarlo.json`` (without its per-run lists) to
``benchmarks/results/safety/NAME.json`` with the machine, the date and the commit (and, with
``--compare``, a :mod:`benchmarks.compare_montecarlo` result; ``--wall``, the command's wall-clock
seconds as measured outside it). ``render`` prints the table (``benchmarks.doc_tables`` uses it).
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "safety"


def record(folder: Path, name: str, compare=None, wall=None, machine=None) -> Path:
    from .bench import commit_id, machine_info

    doc = json.loads((Path(folder) / "montecarlo.json").read_text())
    doc.pop("per_run", None)
    doc.update(name=name, machine=machine or machine_info(), commit=commit_id(),
               date=datetime.date.today().isoformat(), wall_s=wall)
    if compare:
        doc["compare"] = json.loads(Path(compare).read_text())
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def _sci(x):
    return "-" if x is None else f"{x:.2e}"


def render_lines() -> list[str]:
    files = sorted(RESULTS.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"no results in {RESULTS}; run fccbf-jax montecarlo and record it first")
    out = ["| run | machine | engine | runs | sensor noise (N) | column | above F_max (95 % upper bound) | above 1.02 F_max (95 % "
           "upper bound) | peak max / F_max | seconds (first chunk, build included) | steps/s once built |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in files:
        d = json.loads(f.read_text())
        m = d["machine"]
        where = m["device"] if m["backend"] != "cpu" else f"{m['cpu']} ({m['cores']} cores)"
        first = True
        for col, st in d["stats"].items():
            t = d["engine"]["timing"][col]
            sps = t.get("steps_per_s")
            out.append(
                f"| {d['name'] if first else ''} | {where if first else ''} | {d['engine']['name'] if first else ''} "
                f"| {d['n'] if first else ''} | {d['spec']['noise'] if first else ''} | {col} | {st['runs_above_fmax']} ({_sci(st['upper95_fmax'])}) "
                f"| {st['runs_above_1.02fmax']} ({_sci(st['upper95_1.02fmax'])}) "
                f"| {st['peak_max_N'] / d['force_max_N']:.4f} | {t['seconds']:.1f} ({t['first_chunk_s']:.1f}) "
                f"| {'-' if sps is None else f'{sps:.3g}'} |")
            first = False
    dates = sorted({json.loads(f.read_text())["date"] for f in files})
    commits = sorted({json.loads(f.read_text())["commit"] for f in files})
    out += ["", f"Commits {commits}, dates {dates}; results in `benchmarks/results/safety/` (one file a run, "
                "`python -m benchmarks.safety_runs record`)."]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("folder", type=Path)
    r.add_argument("name")
    r.add_argument("--compare", type=Path, default=None)
    r.add_argument("--wall", type=float, default=None)
    sub.add_parser("render")
    args = p.parse_args(argv)
    if args.cmd == "record":
        print(record(args.folder, args.name, args.compare, args.wall))
    else:
        print("\n".join(render_lines()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
