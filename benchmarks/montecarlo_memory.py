"""The Monte Carlo's peak memory against its number of runs (``docs/robust_overview.md``, "Bounded memory").

    python -m benchmarks.montecarlo_memory run [--n 4096,100000,1000000] [--steps 300] [--out DIR]
    python -m benchmarks.montecarlo_memory render                                    # the table, from the file

Runs ``fccbf-jax montecarlo`` (:data:`COMMAND`, ``--steps`` samples a run) once per ``--n``, each in its own
process, and writes ``benchmarks/results/montecarlo_memory.json``: each run's peak resident memory (the
process's ``ru_maxrss``, as ``/usr/bin/time -v`` reports it), wall-clock seconds and the size of its
``montecarlo_runs.npz``, with the machine, the date and the commit; ``render`` (what ``benchmarks.doc_tables``
calls) reads only that file. At ``--steps 300`` the tool does not reach the surface in sec. VI: such a run checks
the memory and the plumbing, not the force limit. A benchmark measures and reports; it asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "montecarlo_memory.json"
COMMAND = ("fccbf-jax montecarlo --scenario experiment --controller fcscc --barrier robust --model-stiffness 450 "
           "--noise 0.1")


def run(ns, steps: int, out: Path) -> dict:
    from .bench import commit_id, machine_info

    rows, engine = [], None
    for n in ns:
        folder = out / f"n{n}"
        cmd = [sys.executable, "-m", "fccbf_jax", *COMMAND.split()[1:], "--n", str(n), "--steps", str(steps),
               "--out", str(folder), "--force"]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        if status != 0:
            raise SystemExit(f"{' '.join(cmd)} failed (status {status})")
        engine = json.loads((folder / "montecarlo.json").read_text())["engine"]["name"]
        rows.append({"n": n, "max_rss_kb": usage.ru_maxrss, "wall_s": round(wall, 2),
                     "runs_npz_bytes": (folder / "montecarlo_runs.npz").stat().st_size})
        print(f"n={n}: peak RSS {usage.ru_maxrss / 1e6:.2f} GB, {wall:.0f} s")
    doc = {"command": f"{COMMAND} --steps {steps}", "engine": engine, "runs": rows, "machine": machine_info(),
           "commit": commit_id(), "date": datetime.date.today().isoformat(),
           "conditions": f"each --n in its own process, both columns; {steps} samples a run"}
    RESULTS.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {RESULTS}")
    return doc


def render_lines() -> list[str]:
    d = json.loads(RESULTS.read_text())
    m = d["machine"]
    rows = [f"`{d['command']}` with `--n` below (`python -m benchmarks.montecarlo_memory run`; the peak: the "
            f"process's `ru_maxrss`); {m['cores']}-core {m['cpu']}, jax {m['jax']}, the {d['engine']} engine;"
            f" commit {d['commit']}, {d['date']}; {d['conditions']}; `benchmarks/results/{RESULTS.name}`.",
            "", "| runs | peak resident memory (GB) | wall-clock (s) | `montecarlo_runs.npz` (MB) |", "|---|---|---|---|"]
    for r in d["runs"]:
        rows.append(f"| {r['n']} | {r['max_rss_kb'] / 1e6:.2f} | {r['wall_s']:.0f} | {r['runs_npz_bytes'] / 1e6:.1f} |")
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.montecarlo_memory")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--n", default="4096,100000,1000000")
    r.add_argument("--steps", type=int, default=300)
    r.add_argument("--out", default="fccbf-out/montecarlo_memory")
    sub.add_parser("render")
    a = ap.parse_args(argv)
    if a.cmd == "run":
        run([int(x) for x in a.n.split(",")], a.steps, Path(a.out))
    else:
        print("\n".join(render_lines()))


if __name__ == "__main__":
    main()
