"""The tuning methods compared at equal seconds (``docs/tuning.md``), run and rendered from results files.

    python -m benchmarks.tuning_compare run --problem robust --budget 180 [--cpu 0] [--methods ...]
    python -m benchmarks.tuning_compare render --problem robust --budget 180   # the markdown table

``run`` calls ``python -m fccbf_tuning.compare`` (every method from the paper's gains, the same seconds
each, scored on the same held-out draws) into ``--out`` (default ``fccbf-out/compare-<problem>-<budget>``),
then keeps a compact copy of its ``compare.json`` (every run's held-out scores at the report times, its
rollouts and training loss, the compile times; not the snapshots) with the machine, the engine, the date
and the commit in ``benchmarks/results/compare/<problem>_<budget>.json``, each method's held-out-best gains
beside it (``<problem>_<budget>_params_<method>.json``, for ``fccbf-jax montecarlo --params``; constant-gain
problems), and its figure in ``docs/figures/compare_<problem>_<budget>.png``. ``--cpu N`` pins the run to one core (two comparisons can
then run side by side on a 2-core machine, each on its own core, as the tables say). ``render`` prints the
table that ``docs/tuning.md`` holds (``python -m benchmarks.doc_tables``), from that file only.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "compare"
FIGURES = ROOT / "docs" / "figures"


def results_path(problem: str, budget: float) -> Path:
    return RESULTS / f"{problem}_{budget:g}.json"


def params_path(problem: str, budget: float, method: str) -> Path:
    """Where ``run`` keeps a method's held-out-best gains (``params_<method>.json`` of the comparison)."""
    return RESULTS / f"{problem}_{budget:g}_params_{method}.json"


def compact(doc: dict) -> dict:
    """``compare.json`` without the snapshots (the table and the figure need the held-out scores only)."""
    keep = ("method", "seed", "training_loss", "rollouts", "wall_s", "times_s", "heldout", "best_theta")
    out = {k: v for k, v in doc.items() if k != "runs"}
    out["runs"] = [{k: r[k] for k in keep if k in r} for r in doc["runs"]]
    return out


def run(problem: str, budget: float, methods: str | None, out: Path, cpu: int | None, force: bool,
        extra=()) -> int:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})      # before JAX starts its threads
    from fccbf_tuning.compare import main as compare_main

    from .bench import commit_id, machine_info

    argv = ["--problem", problem, "--budget", f"{budget:g}", "--out", str(out), *extra]
    if methods:
        argv += ["--methods", methods]
    if force:
        argv.append("--force")
    rc = compare_main(argv)
    if rc != 0:
        return rc
    doc = compact(json.loads((out / "compare.json").read_text()))
    shown = [a for i, a in enumerate(argv) if a not in ("--out", "--force") and (i == 0 or argv[i - 1] != "--out")]
    machine = machine_info()
    if cpu is not None:
        machine = {**machine, "cores": 1, "pinned_cpu": cpu}
    doc.update({"machine": machine, "commit": commit_id(), "date": datetime.date.today().isoformat(),
                "command": "python -m fccbf_tuning.compare " + " ".join(shown)})
    RESULTS.mkdir(parents=True, exist_ok=True)
    dest = results_path(problem, budget)
    dest.write_text(json.dumps(doc, indent=1) + "\n")
    FIGURES.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "compare.png", FIGURES / f"compare_{problem}_{budget:g}.png")
    kept = [dest, FIGURES / f"compare_{problem}_{budget:g}.png"]
    for f in sorted(out.glob("params_*.json")):     # each method's held-out-best gains (montecarlo --params)
        kept.append(params_path(problem, budget, f.stem[len("params_"):]))
        shutil.copyfile(f, kept[-1])
    print("kept " + ", ".join(str(k.relative_to(ROOT)) for k in kept))
    return 0


def render_lines(problem: str, budget: float) -> list[str]:
    """The table of one comparison (median [min, max] over seeds, the best median bold) with its provenance:
    the machine, the engine, the commit, the date, the compile times and each method's rollouts."""
    from fccbf_tuning.compare import summary_table

    path = results_path(problem, budget)
    d = json.loads(path.read_text())
    m = d["machine"]
    cores = f"pinned to one core of a {m.get('cpu', '?')}" if m.get("pinned_cpu") is not None else \
        f"{m.get('cores', '?')}-core {m.get('cpu', '?')}"
    rollouts = {}
    for r in d["runs"]:
        rollouts.setdefault(r["method"], []).append(int(r["rollouts"]))
    counts = ", ".join(f"{k} {min(v)}-{max(v)}" for k, v in rollouts.items())
    comp = ", ".join(f"{k} {v:.0f} s" for k, v in d.get("compile_s", {}).items()
                     if not k.endswith("_s"))      # grad_step_s: one gradient's time, not a compile
    head = (f"`{d['command']}`: {cores}, jax {m.get('jax', '?')}, engine {d.get('engine', {}).get('name', '?')}, "
            f"float64; commit {d['commit']}, {d['date']}; `{path.relative_to(ROOT)}`. Rollouts in the budget "
            f"(value-and-gradient points and line-search trials counted): {counts}. Compiled before the clocks: "
            f"{comp}.")
    table = summary_table(d).rstrip("\n").split("\n")
    return [head, "", *table]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.tuning_compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--problem", required=True)
    r.add_argument("--budget", type=float, default=180.0)
    r.add_argument("--methods", default=None)
    r.add_argument("--cpu", type=int, default=None, help="pin to this core (os.sched_setaffinity)")
    r.add_argument("--out", default=None)
    r.add_argument("--force", action="store_true", help="write into an existing non-empty --out")
    s = sub.add_parser("render")
    s.add_argument("--problem", required=True)
    s.add_argument("--budget", type=float, default=180.0)
    args, extra = p.parse_known_args(argv)
    if args.cmd == "run":
        out = Path(args.out or f"fccbf-out/compare-{args.problem}-{args.budget:g}")
        return run(args.problem, args.budget, args.methods, out, args.cpu, args.force, extra)
    print("\n".join(render_lines(args.problem, args.budget)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
