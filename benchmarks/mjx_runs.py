"""``fccbf-jax mjx`` kept as results files, and the tables of ``docs/mjx.md`` rendered from them.

    python -m benchmarks.mjx_runs run [--barrier paper,robust] [--out DIR]   # the command per barrier (minutes each)
    python -m benchmarks.mjx_runs record DIR BARRIER [--wall SECONDS]         # a run made by hand
    python -m benchmarks.mjx_runs render [--barrier paper|robust]            # the tables, from the files

``record`` copies ``DIR/mjx_summary.json`` to ``benchmarks/results/mjx_<barrier>.json`` with the command,
the machine, the date, the commit and the wall-clock seconds; ``render`` (what ``benchmarks.doc_tables``
calls) reads only those files. A benchmark measures and reports; it asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
NAMES = {"impedance": "impedance", "fcscc": "FCSCC", "fcscc_ndob": "NDOB-FCSCC"}


def _path(barrier: str) -> Path:
    return RESULTS / f"mjx_{barrier}.json"


def record(folder, barrier: str, wall=None) -> Path:
    from .bench import commit_id, machine_info

    doc = json.loads((Path(folder) / "mjx_summary.json").read_text())
    if doc.get("barrier") != barrier:
        raise SystemExit(f"{folder}/mjx_summary.json is a run of the {doc.get('barrier')!r} barrier, not {barrier!r}")
    doc.update(command="fccbf-jax mjx" + ("" if barrier == "paper" else f" --barrier {barrier}"),
               machine=machine_info(), commit=commit_id(), date=datetime.date.today().isoformat(), wall_s=wall)
    path = _path(barrier)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")
    return path


def run(barriers, out: Path) -> None:
    for barrier in barriers:
        folder = out / barrier
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fccbf_jax.apps.cli", "mjx", "--barrier", barrier, "--out", str(folder),
                        "--force"], check=True)
        record(folder, barrier, time.perf_counter() - t0)


def _cell(p: dict | None) -> str:
    if p is None:
        return "-"
    if not p.get("diverged", not p.get("finite", True)):
        return f"{p['peak_force_N']:.4f} / {p['final_force_N']:.4f}"
    return f"diverges at {p['diverged_at_s']:.3f} s (peak {p['peak_before_divergence_N']:.1f} before)"


def render_lines(barrier: str) -> list[str]:
    doc = json.loads(_path(barrier).read_text())
    m = doc["machine"]
    wall = "" if doc.get("wall_s") is None else f" ({doc['wall_s']:.0f} s)"
    if barrier == "paper":
        told = "the paper's barrier, told the true stiffness"
    else:
        lo, hi = doc["belief_interval_N_per_m"]
        told = f"the robust barrier, told K in [{lo:g}, {hi:g}] N/m for the Puma's surfaces, [200, 2000] for the UR5e"
    lines = [f"`{doc['command']}`{wall}, {doc['steps']} steps at 1 kHz, float64, {told}; {m['cpu']} "
             f"({m['cores']} cores), jax {m['jax']}; commit {doc['commit']}, {doc['date']}; "
             f"`benchmarks/results/mjx_{barrier}.json`. Each cell: peak / final contact force (N).", "",
             "| plant | " + " | ".join(NAMES.values()) + " | F_max (N) |", "|---|---|---|---|---|"]
    a, b, u = doc["a_spring"], doc["b_mujoco_contact"], doc["ur5e"]
    rows = [("Puma, MJX + spring (a)", {k: a[k]["mjx"] for k in NAMES if k in a}, 50.0),
            ("Puma, analytic plant (same inertias)", {k: a[k]["analytic"] for k in NAMES if k in a}, 50.0),
            ("Puma, MJX + MuJoCo contact (b)", {k: b[k] for k in NAMES if k in b}, b["force_max_N"]),
            ("UR5e-like arm (`fccbf_jax/assets/ur5e.xml`), MJX + spring", {k: u[k] for k in NAMES if k in u},
             u["force_max_N"])]
    for label, cells, fmax in rows:
        lines.append(f"| {label} | " + " | ".join(_cell(cells.get(k)) for k in NAMES) + f" | {fmax:g} |")
    g = doc.get("gradient_dcost_dKd")
    if g:
        rev = g["reverse_mode"]
        lines += ["", f"d cost / d K_d through 300 MJX steps (the spring): forward mode {g['forward_mode']:.10g}, "
                      f"reverse mode {rev if isinstance(rev, str) else format(rev, '.10g')}, central differences "
                      f"{g['central_fd']:.10g}."]
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.mjx_runs", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--barrier", default="paper,robust")
    r.add_argument("--out", default="fccbf-out/mjx_runs")
    rec = sub.add_parser("record")
    rec.add_argument("folder")
    rec.add_argument("barrier", choices=("paper", "robust"))
    rec.add_argument("--wall", type=float, default=None)
    rd = sub.add_parser("render")
    rd.add_argument("--barrier", choices=("paper", "robust"), default="paper")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        run(args.barrier.split(","), Path(args.out))
    elif args.cmd == "record":
        record(args.folder, args.barrier, args.wall)
    else:
        print("\n".join(render_lines(args.barrier)))


if __name__ == "__main__":
    main()
