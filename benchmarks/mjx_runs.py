"""``fccbf-jax mjx`` kept as results files, and the tables of ``docs/mjx.md`` rendered from them.

    python -m benchmarks.mjx_runs run [--barrier paper,robust] [--out DIR]   # the command per barrier (minutes each)
    python -m benchmarks.mjx_runs record DIR BARRIER [--wall SECONDS]         # a run made by hand
    python -m benchmarks.mjx_runs render [--barrier paper|robust]            # the tables, from the files
    python -m benchmarks.mjx_runs run --robot panda --steps 1000             # an arm from its URDF (docs/arms.md)

``record`` copies ``DIR/mjx_summary.json`` to ``benchmarks/results/mjx_<barrier>.json`` (an arm's run of
``fccbf-jax mjx --robot NAME``: ``mjx_<barrier>_<NAME>.json``) with the command,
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


def _path(barrier: str, robot: str | None = None) -> Path:
    return RESULTS / (f"mjx_{barrier}.json" if robot is None else f"mjx_{barrier}_{robot}.json")


def record(folder, barrier: str, wall=None, commit=None) -> Path:
    """``commit``: the commit whose code ran (default: this checkout's, :func:`benchmarks.bench.commit_id`)."""
    from .bench import commit_id, machine_info

    doc = json.loads((Path(folder) / "mjx_summary.json").read_text())
    if doc.get("barrier") != barrier:
        raise SystemExit(f"{folder}/mjx_summary.json is a run of the {doc.get('barrier')!r} barrier, not {barrier!r}")
    robot = doc.get("robot")      # an arm's run (``--robot``) names its arm; the Puma's reference run does not
    command = "fccbf-jax mjx" + ("" if barrier == "paper" else f" --barrier {barrier}")
    if robot is not None:
        command += f" --robot {robot} --steps {doc['steps']}"
    doc.update(command=command, machine=machine_info(), commit=commit or commit_id(),
               date=datetime.date.today().isoformat(), wall_s=wall)
    path = _path(barrier, robot)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")
    return path


def run(barriers, out: Path, robot=None, steps=None) -> None:
    for barrier in barriers:
        folder = out / (barrier if robot is None else f"{barrier}_{robot}")
        extra = ([] if robot is None else ["--robot", robot]) + ([] if steps is None else ["--steps", str(steps)])
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fccbf_jax.apps.cli", "mjx", "--barrier", barrier, "--out", str(folder),
                        "--force", *extra], check=True)
        record(folder, barrier, time.perf_counter() - t0)


#: the arms whose MJX-from-URDF runs docs/arms.md shows (``run --robot panda --steps 1000``: MJX is slow on
#: the Panda here; ``run --robot ur5``, the 3000 steps of the task)
ARMS = ("panda", "ur5")


def render_arm_lines(barrier: str = "paper") -> list[str]:
    """MJX from each arm's URDF against the analytic plant (:data:`ARMS`' files; docs/arms.md)."""
    docs = [json.loads(_path(barrier, name).read_text()) for name in ARMS]
    m = docs[0]["machine"]
    lines = [f"`fccbf-jax mjx --robot NAME --steps N`, the paper's spring contact, {docs[0]['belief']}, float64; "
             f"{m['cpu']} ({m['cores']} cores), jax {m['jax']}; commits {sorted({d['commit'] for d in docs})}, "
             f"dates {sorted({d['date'] for d in docs})}; "
             + ", ".join(f"`benchmarks/results/{_path(barrier, n).name}`" for n in ARMS) + ".", "",
             "| arm | steps | controller | peak, MJX (N) | peak, analytic (N) | peak relative difference | "
             "final, MJX (N) | final, analytic (N) | seconds (both plants) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for d in docs:
        for key, r in d["runs"].items():
            lines.append(f"| {d['robot']} ({d['n_joints']}) | {d['steps']} | {NAMES[key]} | {r['mjx']['peak_force_N']:.5f} | "
                         f"{r['analytic']['peak_force_N']:.5f} | {r['peak_rel_diff']:.1e} | {r['mjx']['final_force_N']:.4f} | "
                         f"{r['analytic']['final_force_N']:.4f} | {r['wall_s']:.0f} |")
    return lines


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
    r.add_argument("--robot", default=None, help="an arm from its URDF (fccbf-jax mjx --robot)")
    r.add_argument("--steps", type=int, default=None)
    rec = sub.add_parser("record")
    rec.add_argument("folder")
    rec.add_argument("barrier", choices=("paper", "robust"))
    rec.add_argument("--wall", type=float, default=None)
    rec.add_argument("--commit", default=None, help="the commit whose code ran (default: this checkout's)")
    rd = sub.add_parser("render")
    rd.add_argument("--barrier", choices=("paper", "robust"), default="paper")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        run(args.barrier.split(","), Path(args.out), args.robot, args.steps)
    elif args.cmd == "record":
        record(args.folder, args.barrier, args.wall, args.commit)
    else:
        print("\n".join(render_lines(args.barrier)))


if __name__ == "__main__":
    main()
