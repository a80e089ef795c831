"""The robust barrier's Monte Carlo tables, run and rendered from their results files.

    python -m benchmarks.robust_runs run [--n N] [--n-loop N] [--only NAME,...] [--controller C,...] [--out DIR]   # an hour
    python -m benchmarks.robust_runs render [--group inside|outside|loop|arms|tuned]   # the tables, from JSON

``run`` calls ``fccbf-jax montecarlo`` once per configuration below (sensor and NDOB), into
``DIR/<name>_<controller>/`` (default ``fccbf-out/robust``), and keeps a compact summary of each in
``benchmarks/results/robust/<name>_<controller>.json`` (the columns' statistics, the spec, how the world
broke the statement, the engine, the machine, the date and the commit; for the configurations outside the
stated interval also each run's stiffness, peak and flag). ``render`` prints the markdown tables that
``docs/robust_barrier.md`` (groups ``inside`` and ``outside``) and ``docs/real_loop.md`` (group ``loop``: the
robot's loop, run with the ``jax.vmap`` engine on ``--n-loop`` surfaces) hold, from those files only, so a
figure there cannot drift from its run; group ``arms``, ``docs/arms.md``; group ``tuned`` (the gains of the
tuning comparison, ``--params`` files kept in ``benchmarks/results/compare/``), ``docs/tuning.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "robust"

COMMON = ["--model-stiffness", "450", "--noise", "0.1", "--barrier", "robust"]
#: name -> (what the table says, the montecarlo options beyond COMMON, group: inside the statement (True),
#: outside it (False), or "loop" (inside it, behind a robot's loop: docs/real_loop.md))
CONFIGS = {
    # inside the statement (the issue-9 tables): nothing may get worse
    "vi_k100-2000": ("sec. VI, K 100-2000 N/m", ["--scenario", "experiment"], True),
    "vi_deep": ("sec. VI, deep reference (15 cm)", ["--scenario", "experiment", "--reference", "depth",
                                                    "--reference-depth", "0.15", "--exact-baseline"], True),
    "vi_k50-5000_offset5mm": ("sec. VI, K 50-5000 N/m, surface error 5 mm std (delta 15 mm)",
                              ["--scenario", "experiment", "--k-low", "50", "--k-high", "5000",
                               "--surface-offset-std", "0.005"], True),
    "v_k100-2000": ("sec. V (F_max 50 N), K 100-2000 N/m", ["--scenario", "simulation"], True),
    "vi_hertz": ("sec. VI, Hertz, K_eq 100-2000 N/m, told [100, 3000] and p_max 1.5",
                 ["--scenario", "experiment", "--contact", "hertz", "--belief-k-high", "3000",
                  "--law-exponent", "1.5"], True),
    "vi_hunt-crossley": ("sec. VI, Hunt-Crossley, told [100, 3000] and p_max 1.5",
                         ["--scenario", "experiment", "--contact", "hunt-crossley", "--belief-k-high", "3000",
                          "--law-exponent", "1.5"], True),
    # outside it (issue 27): the limit must hold anyway, the flag must say so
    "vi_stiff2000-20000": ("sec. VI, K 2000-20000 N/m, told [100, 2000]",
                           ["--scenario", "experiment", "--k-low", "2000", "--k-high", "20000", "--belief-k-low",
                            "100", "--belief-k-high", "2000", "--exact-baseline"], False),
    "v_stiff2000-20000": ("sec. V, K 2000-20000 N/m, told [100, 2000]",
                          ["--scenario", "simulation", "--k-low", "2000", "--k-high", "20000", "--belief-k-low",
                           "100", "--belief-k-high", "2000", "--exact-baseline"], False),
    "vi_offset10mm": ("sec. VI, surface error 10 mm std, told delta = 0",
                      ["--scenario", "experiment", "--surface-offset-std", "0.01", "--belief-surface-offset", "0",
                       "--exact-baseline"], False),
    "v_offset10mm": ("sec. V, surface error 10 mm std, told delta = 0",
                     ["--scenario", "simulation", "--surface-offset-std", "0.01", "--belief-surface-offset", "0",
                      "--exact-baseline"], False),
    "vi_tilt10": ("sec. VI, normal tilted 10 deg std", ["--scenario", "experiment", "--tilt-std", "10",
                                                        "--exact-baseline"], False),
    "v_tilt10": ("sec. V, normal tilted 10 deg std", ["--scenario", "simulation", "--tilt-std", "10",
                                                      "--exact-baseline"], False),
    "vi_slide": ("sec. VI, sliding at 5 cm/s up a 5 deg slope", ["--scenario", "experiment", "--slide-speed", "0.05",
                                                               "--slope", "5", "--exact-baseline"], False),
    "v_slide": ("sec. V, sliding at 5 cm/s up a 5 deg slope", ["--scenario", "simulation", "--slide-speed", "0.05",
                                                             "--slope", "5", "--exact-baseline"], False),
    # the robot's loop (issue 28), inside the statement
    "vi_force_delay5": ("sec. VI, force read 5 samples late, told", ["--scenario", "experiment", "--force-delay", "5"],
                        "loop"),
    "vi_force_delay5_untold": ("sec. VI, force read 5 samples late, NOT told",
                               ["--scenario", "experiment", "--force-delay", "5", "--untold-delay"], "loop"),
    "v_force_delay5": ("sec. V, force read 5 samples late, told", ["--scenario", "simulation", "--force-delay", "5"],
                       "loop"),
    # the FCI's timing (one sample late, libfranka's 100 Hz command low-pass, 1e-3 of commands lost) on the
    # Puma, whose gravity torques (273 N m on joint 2) the Panda's torque limits cannot hold
    "vi_fci_timing": ("sec. VI, one sample late, 100 Hz command low-pass, 1e-3 lost, told",
                      ["--scenario", "experiment", "--actuation-delay", "1", "--command-filter-hz", "100",
                       "--drop-rate", "0.001"], "loop"),
    "v_fci_timing": ("sec. V, one sample late, 100 Hz command low-pass, 1e-3 lost, told",
                     ["--scenario", "simulation", "--actuation-delay", "1", "--command-filter-hz", "100",
                      "--drop-rate", "0.001"], "loop"),
    "vi_fci_timing_fd5": ("sec. VI, the same and the force read 5 samples late, told",
                          ["--scenario", "experiment", "--actuation-delay", "1", "--command-filter-hz", "100",
                           "--drop-rate", "0.001", "--force-delay", "5"], "loop"),
    "v_fci_timing_fd5": ("sec. V, the same and the force read 5 samples late, told",
                         ["--scenario", "simulation", "--actuation-delay", "1", "--command-filter-hz", "100",
                          "--drop-rate", "0.001", "--force-delay", "5"], "loop"),
    "vi_fci_timing_md2": ("sec. VI, the same and the joint state 2 samples old, told",
                          ["--scenario", "experiment", "--actuation-delay", "1", "--command-filter-hz", "100",
                           "--drop-rate", "0.001", "--measurement-delay", "2"], "loop"),
    "v_fci_timing_md2": ("sec. V, the same and the joint state 2 samples old, told",
                         ["--scenario", "simulation", "--actuation-delay", "1", "--command-filter-hz", "100",
                          "--drop-rate", "0.001", "--measurement-delay", "2"], "loop"),
    # the same with the executed torque reported (Franka's tau_J_d): the NDOB compares its model with what
    # acted, a lost command included (run for the NDOB; the rows above ran before the report existed)
    "vi_fci_timing_report": ("sec. VI, one sample late, 100 Hz command low-pass, 1e-3 lost, the executed torque "
                             "reported, told",
                             ["--scenario", "experiment", "--actuation-delay", "1", "--command-filter-hz", "100",
                              "--drop-rate", "0.001", "--reported-torque", "on"], "loop"),
    "v_fci_timing_report": ("sec. V, one sample late, 100 Hz command low-pass, 1e-3 lost, the executed torque "
                            "reported, told",
                            ["--scenario", "simulation", "--actuation-delay", "1", "--command-filter-hz", "100",
                             "--drop-rate", "0.001", "--reported-torque", "on"], "loop"),
    # the force late and the joint state old, with the executed torque reported (2026-12-25)
    "vi_fci_timing_fd5_report": ("sec. VI, the same with the torque reported and the force read 5 samples late, told",
                                 ["--scenario", "experiment", "--actuation-delay", "1", "--command-filter-hz", "100",
                                  "--drop-rate", "0.001", "--reported-torque", "on", "--force-delay", "5"], "loop"),
    "v_fci_timing_fd5_report": ("sec. V, the same with the torque reported and the force read 5 samples late, told",
                                ["--scenario", "simulation", "--actuation-delay", "1", "--command-filter-hz", "100",
                                 "--drop-rate", "0.001", "--reported-torque", "on", "--force-delay", "5"], "loop"),
    "vi_fci_timing_md2_report": ("sec. VI, the same with the torque reported and the joint state 2 samples old, told",
                                 ["--scenario", "experiment", "--actuation-delay", "1", "--command-filter-hz", "100",
                                  "--drop-rate", "0.001", "--reported-torque", "on", "--measurement-delay", "2"],
                                 "loop"),
    "v_fci_timing_md2_report": ("sec. V, the same with the torque reported and the joint state 2 samples old, told",
                                ["--scenario", "simulation", "--actuation-delay", "1", "--command-filter-hz", "100",
                                 "--drop-rate", "0.001", "--reported-torque", "on", "--measurement-delay", "2"],
                                "loop"),
    # the Panda behind --loop franka (its torque and rate limits too), the sec.-V-like task
    "panda_v_ideal": ("Panda, sec.-V-like task, the ideal loop", ["--robot", "panda", "--scenario", "simulation"],
                      "loop"),
    "panda_v_franka": ("Panda, sec.-V-like task, --loop franka, told",
                       ["--robot", "panda", "--scenario", "simulation", "--loop", "franka"], "loop"),
    "panda_v_franka_fd5": ("Panda, sec.-V-like task, --loop franka and the force read 5 samples late, told",
                           ["--robot", "panda", "--scenario", "simulation", "--loop", "franka", "--force-delay", "5"],
                           "loop"),
    "panda_v_franka_md2": ("Panda, sec.-V-like task, --loop franka and the joint state 2 samples old, told, "
                           "NOT told that commands may be lost (--told-drops off)",
                           ["--robot", "panda", "--scenario", "simulation", "--loop", "franka",
                            "--measurement-delay", "2", "--told-drops", "off"], "loop"),
    "panda_v_franka_md2_drops": ("Panda, sec.-V-like task, --loop franka and the joint state 2 samples old, told, "
                                 "and told that commands may be lost (--told-drops on, the default there)",
                                 ["--robot", "panda", "--scenario", "simulation", "--loop", "franka",
                                  "--measurement-delay", "2", "--told-drops", "on"], "loop"),
    # the sec.-VI-like task on the Panda (gains a Franka can follow), the same loop
    "panda_vi_ideal": ("Panda, sec.-VI-like task, the ideal loop", ["--robot", "panda", "--scenario", "experiment"],
                       "loop"),
    "panda_vi_franka": ("Panda, sec.-VI-like task, --loop franka, told",
                        ["--robot", "panda", "--scenario", "experiment", "--loop", "franka"], "loop"),
    "v_act_delay1_untold": ("sec. V, actuation delay 1 sample, NOT told",
                            ["--scenario", "simulation", "--actuation-delay", "1", "--untold-delay"], "loop"),
    # other arms (docs/arms.md): the Panda on the sec.-VI-like task, the ideal loop, --n surfaces
    "panda_vi_k100-2000": ("Panda, sec.-VI-like task, K 100-2000 N/m", ["--robot", "panda", "--scenario", "experiment"],
                           "arms"),
    # tuned gains (docs/tuning.md): each method's held-out-best gains of the robust comparison at 180 s
    # (benchmarks.tuning_compare keeps them beside its results), on the draws of the sec. VI rows; the sensor
    # FCSCC only (the gains' controller). The paper's gains under the same barrier are vi_k100-2000.
    "tuned_robust180_lbfgs": ("sec. VI, K 100-2000 N/m, L-BFGS's gains of the robust comparison (180 s)",
                              ["--scenario", "experiment", "--params",
                               "benchmarks/results/compare/robust_180_params_lbfgs.json"], "tuned"),
    "tuned_robust180_cmaes": ("sec. VI, K 100-2000 N/m, CMA-ES's gains of the robust comparison (180 s)",
                              ["--scenario", "experiment", "--params",
                               "benchmarks/results/compare/robust_180_params_cmaes.json"], "tuned"),
}
CONTROLLERS = ("fcscc", "fcscc_ndob")
#: a configuration's group (its CONFIGS entry's third element) by name (``render --group``)
GROUP_NAMES = {True: "inside", False: "outside", "loop": "loop", "arms": "arms", "tuned": "tuned"}
#: the configurations of one controller alone (tuned gains: the controller of their params file)
ONLY_CONTROLLER = {"tuned": "fcscc"}


def _commit() -> str:
    from .bench import commit_id

    return commit_id()


def run(args) -> int:
    from fccbf_jax.apps.cli import main as fccbf_main

    from .bench import machine_info

    names = [n for n in CONFIGS if not args.only or n in args.only.split(",")]
    RESULTS.mkdir(parents=True, exist_ok=True)
    for name in names:
        label, extra, inside = CONFIGS[name]
        # --n sets every row; --n-loop the loop rows alone (the jax.vmap engine: 256 unless either is given)
        n = (args.n_loop or args.n or 256) if inside == "loop" else (args.n or 1000)
        ctrls = [c for c in CONTROLLERS if not args.controller or c in args.controller.split(",")]
        if inside in ONLY_CONTROLLER:
            ctrls = [c for c in ctrls if c == ONLY_CONTROLLER[inside]]
        for ctrl in ctrls:
            out = Path(args.out) / f"{name}_{ctrl}"
            argv = ["montecarlo", *COMMON, *extra, "--controller", ctrl, "--n", str(n), "--out", str(out),
                    "--force"]
            print(f"== {name} {ctrl}: fccbf-jax {' '.join(argv[1:])}", flush=True)
            t0 = time.perf_counter()
            rc = fccbf_main(argv)
            wall = time.perf_counter() - t0
            if rc != 0:
                print(f"   exit {rc}", flush=True)
                return rc
            doc = json.loads((out / "montecarlo.json").read_text())
            summary = {"name": name, "label": label, "controller": ctrl, "inside_statement": inside,
                       "command": "fccbf-jax " + " ".join(argv[1:-3]), "n": doc["n"], "stats": doc["stats"],
                       "spec": doc["spec"], "statement_breaks": doc["statement_breaks"], "engine": doc["engine"],
                       "force_max_N": doc["force_max_N"], "exact": doc["exact"], "wall_s": wall,
                       "loop": doc.get("loop"),
                       "machine": machine_info(), "date": datetime.date.today().isoformat(), "commit": _commit()}
            if inside is False:
                robust = doc["per_run"]["robust"]
                summary["per_run"] = {"plant_stiffness": robust["plant_stiffness"],
                                      "peak_force": robust["peak_force"], "flagged": robust["flagged"]}
            (RESULTS / f"{name}_{ctrl}.json").write_text(json.dumps(summary, indent=1) + "\n")
            col = list(doc["stats"])[-1]       # the candidate: "robust", or "tuned" with --params
            st = doc["stats"][col]
            print(f"   {col}: peak max {_fmt(st.get('peak_max_N'), '{:.4f}')} N of {doc['force_max_N']:g}, divergent "
                  f"{st['divergent']}, flagged {st.get('flagged')}, {wall:.0f} s", flush=True)
    return 0


def _fmt(v, f):
    return "-" if v is None else f.format(v)


def render_lines(group=None) -> list[str]:
    """The tables of ``group`` (``inside``, ``outside``, ``loop`` or all), from the results files alone."""
    files = sorted(RESULTS.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"no results in {RESULTS}; run python -m benchmarks.robust_runs run first")
    docs = {(d["name"], d["controller"]): d for d in (json.loads(f.read_text()) for f in files)}
    out = []
    for ctrl, title in (("fcscc", "Force sensor (FCSCC, sec. VI gains a = 300, b = 35; sec. V the same poles)"),
                        ("fcscc_ndob", "Sensorless (NDOB-FCSCC, the paper's gains of each section)")):
        for inside in (True, False, "loop", "arms", "tuned"):
            if group and GROUP_NAMES[inside] != group:
                continue
            rows = [docs[(n, ctrl)] for n in CONFIGS if (n, ctrl) in docs and CONFIGS[n][2] == inside]
            if not rows:
                continue
            where = {True: "inside the statement", False: "outside the statement",
                     "loop": "behind a robot's loop, inside the statement",
                     "arms": "another arm, inside the statement",
                     "tuned": "inside the statement"}[inside]
            head = "Force sensor (FCSCC), the gains the row names" if inside == "tuned" else title
            out += ["", f"{head}, {where}:", ""]
            out.append("| conditions | column | divergent | flagged | peak max / F_max | P(peak > 1.02 F_max) (95 % upper) "
                       "| tracking IAE mean (N s) | 2 % settling median (s) |"
                       + (" clipped | stopped | QP inexact | half-space gave way | joint limit gave way |"
                          if inside == "loop" else ""))
            out.append("|---|---|---|---|---|---|---|---|" + ("---|---|---|---|---|" if inside == "loop" else ""))
            for d in rows:
                for i, (col, st) in enumerate(d["stats"].items()):
                    told = " (**told the true K**)" if d["exact"].get(col) else ""
                    peak = st.get("peak_max_N")
                    where = "" if d["machine"].get("backend", "cpu") == "cpu" else f", {d['machine']['device']}"
                    label = (d['label'] + (f" ({d['n']} runs, {d['commit']}{where})" if inside == "loop" else "")) \
                        if i == 0 else ""
                    shown_col = {"paper": "the paper's gains and barrier", "tuned": "tuned, robust barrier"}.get(
                        col, col) if inside == "tuned" else col
                    out.append(f"| {label} | {shown_col}{told} | {st['divergent']} | "
                               f"{_fmt(st.get('flagged'), '{:d}')} | {_fmt(None if peak is None else peak / d['force_max_N'], '{:.4f}')} | "
                               f"{_fmt(st.get('p_exceed_1.02fmax'), '{:.3f}')} ({_fmt(st.get('upper95_1.02fmax'), '{:.1e}')}) | "
                               f"{_fmt(st.get('tracking_iae_mean_Ns'), '{:.3f}')} | {_fmt(st.get('settling_median_s'), '{:.3f}')} |"
                               + (f" {_fmt(st.get('clipped'), '{:d}')} | {_fmt(st.get('stopped'), '{:d}')} |"
                                  f" {_fmt(st.get('inexact'), '{:d}')} | {_fmt(st.get('unheld'), '{:d}')} |"
                                  f" {_fmt(st.get('joint_unheld'), '{:d}')} |"
                                  if inside == "loop" else ""))
    shown = [d for d in docs.values() if not group or group == GROUP_NAMES[CONFIGS[d["name"]][2]]]
    machines = sorted({(f"{m['cpu']}, {m['cores']} cores" if m.get("backend", "cpu") == "cpu" else
                        f"{m['device']} ({m['cores']} CPU cores)") + f", jax {m['jax']}"
                       for m in (d["machine"] for d in shown)})
    out += ["", f"{sorted({d['n'] for d in shown})} held-out surfaces a row; {'; '.join(machines)}"
            + (" (a row run on a GPU names it)" if len(machines) > 1 else "")
            + f", engines {sorted({d['engine']['name'] for d in shown})}; commits "
            f"{sorted({d['commit'] for d in shown})}, dates {sorted({d['date'] for d in shown})}; results in "
            "benchmarks/results/robust/."]
    return out


def render(args) -> int:
    try:
        print("\n".join(render_lines(args.group)))
    except FileNotFoundError as exc:
        print(exc, file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.robust_runs", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--n", type=int, default=None, help="surfaces a row (default 1000; the loop rows 256)")
    r.add_argument("--n-loop", type=int, default=None,
                   help="surfaces of the robot-loop rows (the vmap engine; default: --n, else 256)")
    r.add_argument("--controller", default=None,
                   help=f"comma-separated controllers to run (default: all of {', '.join(CONTROLLERS)})")
    r.add_argument("--only", default="")
    r.add_argument("--out", default="fccbf-out/robust")
    rd = sub.add_parser("render")
    rd.add_argument("--group", choices=tuple(GROUP_NAMES.values()), default=None)
    args = ap.parse_args(argv)
    return run(args) if args.cmd == "run" else render(args)


if __name__ == "__main__":
    sys.exit(main())
