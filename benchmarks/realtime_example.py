"""``examples/realtime_mujoco.py`` kept as results files, and the table of ``docs/realtime.md`` rendered from them.

    python -m benchmarks.realtime_example run [--only NAME,...] [--out DIR]   # the example's variants (~1 min each)
    python -m benchmarks.realtime_example render                             # the table, from the files

``run`` runs each variant of :data:`VARIANTS` (the example's command with its options, headless, pinned to
one core where ``--pin-cpu`` is given) and keeps its ``summary.json`` as
``benchmarks/results/realtime_mujoco/<name>.json`` with the command, the machine, the date, the commit and
the wall-clock seconds; ``render`` (what ``benchmarks.doc_tables`` calls) reads only those files. A paced
run measures the machine as much as the code: run it with nothing else on the machine. A benchmark
measures and reports; it asserts nothing.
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

RESULTS = Path(__file__).resolve().parent / "results" / "realtime_mujoco"
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "realtime_mujoco.py"

#: name -> the example's options (``--headless`` added): the docs' defaults, unpaced and paced, and the C step
VARIANTS = {
    "unpaced_10s": ["--no-pace", "--seconds", "10"],
    "paced_10s": ["--seconds", "10"],
    "c_step_paced_10s": ["--c-step", "--seconds", "10"],
    "c_step_unpaced_3s": ["--c-step", "--no-pace", "--seconds", "3"],
}


def run(names, out: Path, pin_cpu=None) -> None:
    from .bench import commit_id, machine_info

    RESULTS.mkdir(parents=True, exist_ok=True)
    for name in names:
        opts = VARIANTS[name] + ["--headless", "--out", str(out / name), "--force"]
        cmd = [sys.executable, str(EXAMPLE), *opts]
        if pin_cpu is not None:
            cmd = ["taskset", "-c", str(pin_cpu), *cmd]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        wall = time.perf_counter() - t0
        doc = json.loads((out / name / "summary.json").read_text())
        doc.update(name=name, command="python examples/realtime_mujoco.py " + " ".join(VARIANTS[name] + ["--headless"]),
                   pinned_cpu=pin_cpu, machine=machine_info(), commit=commit_id(),
                   date=datetime.date.today().isoformat(), wall_s=round(wall, 2))
        path = RESULTS / f"{name}.json"
        path.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {path}")


def _p99(d, key):
    v = (d.get(key) or {}).get("p99_us")
    return "-" if v is None else f"{v:.1f}"


def render_lines() -> list[str]:
    files = [RESULTS / f"{name}.json" for name in VARIANTS if (RESULTS / f"{name}.json").exists()]
    if not files:
        return ["(no runs recorded: `python -m benchmarks.realtime_example run`)"]
    docs = [json.loads(f.read_text()) for f in files]
    m = docs[0]["machine"]
    head = (f"`python -m benchmarks.realtime_example run`: the example against MuJoCo's C engine at 1 kHz, "
            f"{docs[0]['controller']}, {docs[0]['told']}, true stiffness "
            f"{docs[0]['true_stiffness']:g} N/m, sensor noise {docs[0]['noise_std']:g} N; {m['cores']}-core {m['cpu']}, "
            f"jax {m['jax']}; commits {sorted({d['commit'] for d in docs})}, dates {sorted({d['date'] for d in docs})}; "
            "`benchmarks/results/realtime_mujoco/` (one file a row). A missed deadline: the call ended after the next "
            "tick (the plant then goes on with the held torque).")
    rows = [head, "",
            "| run | step | paced | seconds | missed deadlines | step + plant p99 (us) | jitter p99 (us) | peak / F_max "
            "| final force (N) | status bits seen |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for d in docs:
        step = "generated C" if d["c_step"] else ("exported" if d["exported"] else "compiled XLA")
        paced = d["paced"]
        rows.append(f"| {d['name']} | {step} | {'yes' if paced else 'no'} | {d['seconds']:g} | "
                    f"{(str(d['missed_deadlines']) + ' of ' + str(d['ticks'])) if paced else '-'} | "
                    f"{_p99(d, 'work_us') if paced else '-'} | {_p99(d, 'jitter_us') if paced else '-'} | "
                    f"{d['peak_over_fmax']:.4f} | {d['final_force_N']:.3f} | {', '.join(d['status_seen']) or '-'} |")
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.realtime_example")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--only", default=",".join(VARIANTS))
    r.add_argument("--out", default="fccbf-out/realtime_example")
    r.add_argument("--pin-cpu", type=int, default=None)
    sub.add_parser("render")
    a = ap.parse_args(argv)
    if a.cmd == "run":
        names = [n for n in a.only.split(",") if n]
        bad = [n for n in names if n not in VARIANTS]
        if bad:
            raise SystemExit(f"--only: unknown run(s) {bad}; accepted: {', '.join(VARIANTS)}")
        run(names, Path(a.out), a.pin_cpu)
    else:
        print("\n".join(render_lines()))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
