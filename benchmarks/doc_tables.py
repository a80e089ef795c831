"""The tables of measured figures in ``docs/``, generated from ``benchmarks/results/`` so that none can drift.

    python -m benchmarks.doc_tables check     # exit 1, naming each block that differs from its results files
    python -m benchmarks.doc_tables update    # rewrite every block from its results files
    python -m benchmarks.doc_tables list      # the tables and the pages that hold them
    python -m benchmarks.doc_tables prose     # paragraphs with measured-looking numbers, and images, that name no source

A page marks a generated block with two HTML comments (invisible on the site)::

    <!-- table: NAME (python -m benchmarks.doc_tables update) -->
    ...the table, written by this module...
    <!-- end table -->

Each ``NAME`` is a function of :data:`TABLES` that reads results files only (no run, no clock): the
figures and the machine, date and commit of each come from the run that wrote the file.
``tests/test_docs.py`` runs ``check``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DOCS = ROOT / "docs"
BEGIN = re.compile(r"^<!-- table: (?P<name>[a-z0-9-]+) \(python -m benchmarks\.doc_tables update\) -->$")
END = "<!-- end table -->"


def _reproduce(scenario: str) -> list[str]:
    from fccbf_jax.apps.reproduce import format_table

    d = json.loads((RESULTS / f"reproduce_{scenario}.json").read_text())
    m = d["machine"]
    return [f"`{d['command']}`, {d['dtype']}, {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']}); "
            f"commit {d['commit']}, {d['date']}; `benchmarks/results/reproduce_{scenario}.json`:", "",
            *format_table(d["runs"]).split("\n")]


def _mjx(barrier: str) -> list[str]:
    from .mjx_runs import render_lines

    return render_lines(barrier)


def _arms_mjx() -> list[str]:
    from .mjx_runs import render_arm_lines

    return render_arm_lines()


def _delay_stability() -> list[str]:
    from .delay_stability import render_lines

    return render_lines()


def _robust(group: str) -> list[str]:
    from .robust_runs import render_lines

    return render_lines(group)[1:]     # without the leading blank line


def _e(x, digits=1) -> str:
    """``6.3e-5`` style (``digits`` after the point; no exponent padding)."""
    m, e = f"{x:.{digits}e}".split("e")
    return f"{m}e{int(e)}"


def _load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def _machine(d: dict) -> str:
    m = d["machine"]
    return m["device"] if m.get("backend") not in (None, "cpu") else f"{m['cores']}-core {m['cpu']}"


def _readme_results() -> list[str]:
    """The front page's results table: each row's figures from the results file named in it."""
    rows = ["| what | figure | conditions | machine | results file | page |", "|---|---|---|---|---|---|"]

    rep = _load("reproduce_simulation.json")
    r = rep["runs"]
    rows.append(f"| the paper reproduced, sec. V | FCSCC {r['fcscc']['peak_force_N']:.4f} N and NDOB-FCSCC "
                f"{r['fcscc_ndob']['peak_force_N']:.4f} N peak of F_max 50 N; the impedance law "
                f"{r['impedance']['peak_force_N']:.2f} N | `fccbf-jax reproduce`; told the true surface; ideal loop | "
                f"{_machine(rep)}, jax {rep['machine']['jax']}, {rep['dtype']} | `reproduce_simulation.json` | "
                "[reproduce](docs/reproduce.md) |")
    for ctrl, what, cond in (("fcscc", "sensor", "sec. VI, K log-uniform 100-2000 N/m; one fixed belief 450 N/m, "
                              "robust barrier told [100, 2000]; noise 0.1 N; ideal loop"),
                             ("fcscc_ndob", "NDOB", "the same")):
        f = f"robust/vi_k100-2000_{ctrl}.json"
        d = _load(f)
        st = d["stats"]
        rows.append(f"| unknown surfaces, {what} | worst of {d['n']} runs {st['robust']['peak_max_N']:.4f} N of "
                    f"{d['force_max_N']:g}; the paper's barrier {st['paper']['peak_max_N']:.2f} N | {cond} | "
                    f"{_machine(d)} | `{f}` | [robust barrier](docs/robust_overview.md) |")

    f = "safety/cpu_fcscc_robust_vi_noise01_100000.json"
    d = _load(f)
    rb, pp = d["stats"]["robust"], d["stats"]["paper"]
    rows.append(f"| unknown surfaces, sensor, 1e5 runs | {rb['runs_above_1.02fmax']} of {rb['runs']} runs above 1.02 "
                f"F_max (rate <= {_e(rb['upper95_1.02fmax'])}, 95 %), worst {rb['peak_max_N'] / d['force_max_N']:.4f} "
                f"F_max, {rb['runs_above_fmax']} above F_max, {rb['flagged']} runs flagged `BELIEF_VIOLATED`; the "
                f"paper's barrier {pp['runs_above_1.02fmax']} above 1.02 F_max | the same, {rb['runs']} surfaces "
                f"(`--n {rb['runs']}`) | {_machine(d)} | `{f}` | "
                "[safety figures](docs/robust_overview.md#safety-figures-with-their-confidence) |")

    loop = {(name, ctrl): _load(f"robust/panda_v_franka{name}_{ctrl}.json")
            for name in ("", "_fd5", "_md2_drops", "_md2") for ctrl in ("fcscc", "fcscc_ndob")}
    told = [v for k, v in loop.items() if k[0] != "_md2"]
    worst = {k: v["stats"]["robust"]["peak_max_N"] / v["force_max_N"] for k, v in loop.items()}
    clip = {k: v["stats"]["robust"]["clipped"] for k, v in loop.items()}
    total = {key: sum(v["stats"]["robust"][key] for v in told) for key in ("runs_above_1.02fmax", "divergent", "stopped")}
    n = {v["n"] for v in told}
    none = ", ".join(f"{'none' if total[key] == 0 else total[key]} {word}" for key, word in
                     (("runs_above_1.02fmax", "above 1.02 F_max"), ("divergent", "divergent"), ("stopped", "stopped")))
    clipped_main = (f"in {clip[('', 'fcscc')]} (sensor) and {clip[('', 'fcscc_ndob')]} (NDOB) runs, with the force 5 "
                    f"samples late in {clip[('_fd5', 'fcscc')]} / {clip[('_fd5', 'fcscc_ndob')]}, and in "
                    f"{clip[('_md2_drops', 'fcscc')]} / {clip[('_md2_drops', 'fcscc_ndob')]} with the joint state 2 "
                    f"samples old (two commands lost in a row; {clip[('_md2', 'fcscc')]} / {clip[('_md2', 'fcscc_ndob')]} "
                    "before the filter was told that a command may be lost)")
    machines = " / ".join(sorted({_machine(v) for v in told}))
    rows.append(f"| behind a robot's loop | worst of {'/'.join(str(x) for x in sorted(n))} runs "
                f"{worst[('', 'fcscc')]:.4f} F_max (sensor), {worst[('', 'fcscc_ndob')]:.4f} F_max (NDOB); with the "
                f"joint state 2 samples old {worst[('_md2_drops', 'fcscc')]:.4f} / {worst[('_md2_drops', 'fcscc_ndob')]:.4f}; "
                f"{none}; a command clipped by the robot {clipped_main} | the Panda's sec.-V-like task behind "
                "`--loop franka` (one sample late, libfranka's low-pass, torque, rate and joint limits, 1e-3 of "
                "commands lost, the executed torque `tau_J_d` reported), told the loop; one fixed belief 450 N/m, "
                "robust barrier told [100, 2000]; the Puma's rows behind the FCI's timing there too | "
                f"{machines} (float64) | `robust/panda_v_franka*_fcscc*.json` | "
                "[the robot's loop](docs/real_loop.md#measured-behind-the-loop) |")

    lc, xe = _load("cpu_epyc_2core_latency_c.json"), _load("cpu_xeon_2core_latency_c.json")
    a, x = lc["latency"]["fcscc_ndob"], xe["latency"]["fcscc_ndob"]
    rows.append(f"| the generated C step | p99 {a['c_task']['p99_us']:.1f} us (task mode), {a['c_joint']['p99_us']:.1f} us "
                f"(joint mode), NDOB-FCSCC, `cc -O3` (the Xeon VM at `-O2`, an older commit: {x['c_task']['p99_us']:.1f} / "
                f"{x['c_joint']['p99_us']:.1f}) | {_e(a['c_task']['n'], 0)} calls, one core pinned | {_machine(lc)} | "
                "`cpu_epyc_2core_latency_c.json` (the Xeon's: `cpu_xeon_2core_latency_c.json`) | "
                "[1 kHz step](docs/realtime.md) |")

    ll = _load("cpu_epyc_2core_latency_limits.json")
    e = ll["latency_limits"]["franka"]
    rows.append(f"| the generated C step told all of the franka loop | p99 {e['all']['p99_us']:.1f} us, p99.9 "
                f"{e['all']['p999_us']:.1f} us (the QP with joint rows in {100 * e['limited_fraction']:.1f} % of the "
                f"samples: p99 {e['limited']['p99_us']:.1f} us there); C and XLA apart on {e['c_vs_xla_states_apart']} "
                f"of {e['c_vs_xla_states_checked']} states, {e['c_vs_xla_states_apart_inexact']} of them flagged "
                "`FILTER_INEXACT` by one of the two | the Panda's FCSCC joint step, robust barrier, on "
                f"{ll['latency_limits']['samples']} recorded states, one run | {_machine(ll)} | "
                "`cpu_epyc_2core_latency_limits.json` | "
                "[the robot's loop](docs/real_loop.md#the-torque-and-rate-limits-inside-the-filter) |")

    fu, fg = _load("cpu_epyc_2core_fused.json"), _load("cpu_epyc_2core_fused_grad.json")
    b4096 = next(r for r in fu["fused"]["dtypes"]["float64"]["batched"] if r["batch"] == 4096)
    rows.append(f"| the fused C loop | {_sci(b4096['steps_per_s'])} steps/s at batch 4096; value_and_grad "
                f"{fg['fused_grad']['fused']['ratio']:.2f}x the forward | float64 | {_machine(fu)} | "
                "`cpu_epyc_2core_fused.json`, `cpu_epyc_2core_fused_grad.json` | [performance](docs/performance.md) |")

    cu = _load("gpu_h200_fused_cuda.json")
    dt = cu["fused"]["dtypes"]
    big = {k: max(dt[k]["batched"], key=lambda r: r["batch"]) for k in ("float32", "float64")}
    small = {k: next(r for r in dt[k]["batched"] if r["batch"] == 4096) for k in ("float32", "float64")}
    rows.append(f"| the fused CUDA kernel | {_sci(big['float32']['steps_per_s'])} steps/s (float32), "
                f"{_sci(big['float64']['steps_per_s'])} (float64) at batch {big['float32']['batch']}; "
                f"{small['float32']['over_vmap']:.1f}x / {small['float64']['over_vmap']:.1f}x the `jax.vmap` loop at 4096; "
                f"peak force to {_e(small['float32']['max_peak_diff_vs_vmap_N'])} / "
                f"{_e(small['float64']['max_peak_diff_vs_vmap_N'], 2)} N of it | NDOB-FCSCC on the Puma, "
                f"{cu['steps']} steps, one run (`benchmarks/gpu_run.sh`) | {_machine(cu)}, jax {cu['machine']['jax']} | "
                "`gpu_h200_fused_cuda.json` | [performance](docs/performance.md) |")
    return rows


def _provenance(d: dict, files: str) -> str:
    m = d["machine"]
    return (f"Run on {m['device'] if m['backend'] != 'cpu' else m['cpu']} ({m['cores']} cores), jax {m['jax']}, "
            f"commit {d.get('commit', 'unknown')}, {d.get('date', 'date unknown')}; {files}.")


def _gpu() -> list[str]:
    from .gpu_tables import DEFAULT, tables

    d = json.loads(Path(f"{DEFAULT}_fused_cuda.json").read_text())
    return [_provenance(d, "`benchmarks/results/gpu_h200_{fused_cuda,mjx,grad}.json`"), "", *tables(DEFAULT)]


def _latency_limits(name: str = "cpu_epyc_2core_latency_limits.json") -> list[str]:
    from .latency import latency_markdown

    d = json.loads((RESULTS / name).read_text())
    pin = d.get("setup", {}).get("pin_cpu")
    return [_provenance(d, f"`benchmarks/results/{name}`") + (f" Pinned to CPU {pin}." if pin is not None else ""),
            "", *latency_markdown({}, {}, d["latency_limits"])[1:]]


def _sci(x) -> str:
    """``4.27e6`` style (three significant digits), ``-`` for none."""
    return "-" if x is None else _e(x, 2)


def _fused_cpu() -> list[str]:
    d = json.loads((RESULTS / "cpu_epyc_2core_fused.json").read_text())
    f64 = d["fused"]["dtypes"]["float64"]
    one = f64["single"]
    lines = [_provenance(d, "`benchmarks/results/cpu_epyc_2core_fused.json`"), "",
             "| batch | fused, vector C (steps/s) | scalar C (steps/s) | `jax.vmap` loop (steps/s) | vector / scalar C "
             "| vector / vmap | peak force, max difference vs vmap (N) |", "|---|---|---|---|---|---|---|",
             f"| 1 (a block of one: scalar C) | - | {_sci(one['steps_per_s'])} | {_sci(one['vmap_steps_per_s'])} | - | "
             f"{one['over_vmap']:.1f} | {one['peak_diff_vs_vmap_N']:.2g} |"]
    for e in f64["batched"]:
        lines.append(f"| {e['batch']} | {_sci(e['steps_per_s'])} | {_sci(e['scalar_c_steps_per_s'])} | "
                     f"{_sci(e['vmap_steps_per_s'])} | {e['over_scalar_c']:.2f} | {e['over_vmap']:.1f} | "
                     f"{e['max_peak_diff_vs_vmap_N']:.1e} |")
    return lines


def _fused_grad_cpu() -> list[str]:
    def grad(name):
        return json.loads((RESULTS / f"{name}.json").read_text())

    d = grad("cpu_epyc_2core_fused_grad")
    g = d["fused_grad"]
    row = lambda label, r: f"| {label} | {r['forward_s']:.3f} | {r['value_and_grad_s']:.3f} | {r['ratio']:.2f} |"  # noqa: E731
    lines = [_provenance(d, "`benchmarks/results/cpu_epyc_2core_fused_grad.json`; the last three rows: earlier runs, "
                         "each in its own file, same machine"), "",
             "| path | forward (s) | value_and_grad (s) | value_and_grad / forward |", "|---|---|---|---|",
             row("`jax.vmap`", g["vmap"]), row("fused, vector C", g["fused"]), row("fused, scalar C", g["fused_scalar"])]
    for name, label in (("cpu_epyc_2core_fused_grad_scalar", "earlier run, scalar C through `jax.pure_callback`"),
                        ("cpu_epyc_2core_fused_grad_scalar_run1", "another run of it"),
                        ("cpu_epyc_2core_fused_grad_previous", "per-operation block loops, pure_callback")):
        e = grad(name)
        lines.append(row(f"{label} (`{name}.json`, {e['commit']})", e["fused_grad"]["fused"]))
    return lines


def _latency_c() -> list[str]:
    from .latency import latency_markdown

    d = json.loads((RESULTS / "cpu_epyc_2core_latency_c.json").read_text())
    return [_provenance(d, "`benchmarks/results/cpu_epyc_2core_latency_c.json`"), "",
            *latency_markdown(d["latency"], {})[1:]]


def _xeon_latency(part: str) -> list[str]:
    """The Intel Xeon VM's latency (``part="latency"``) or paced-loop (``"paced"``, ``"paced-spin"``) table;
    those files predate the commit and date fields."""
    from .latency import latency_markdown

    name = "cpu_xeon_2core_paced_spin" if part == "paced-spin" else "cpu_xeon_2core_latency_c"
    d = json.loads((RESULTS / f"{name}.json").read_text())
    m = d["machine"]
    head = (f"Run on {m['cpu']} ({m['cores']} cores), jax {m['jax']}, one core pinned "
            f"(`--pin-cpu {d['setup']['pin_cpu']}`), async dispatch {'on' if d['setup']['async_dispatch'] else 'off'}; "
            f"an older commit (the file records none); `benchmarks/results/{name}.json`.")
    body = latency_markdown(d["latency"], {}) if part == "latency" else latency_markdown({}, d["paced"])
    return [head, *body]


_OPTIMIZERS = {"lbfgs": "L-BFGS", "adam": "Adam", "gd": "gradient descent"}


def _tune_default() -> list[str]:
    """``fccbf-tune``'s held-out check (``benchmarks/results/tune_default.json``)."""
    d = json.loads((RESULTS / "tune_default.json").read_text())
    st = d["heldout"]["stats"]
    method = _OPTIMIZERS.get(d["optimizer"]["name"], d["optimizer"]["name"])
    cols = [("paper", "paper gains, robust barrier"), ("tuned", f"tuned ({method})"),
            ("random_search", "random search"), ("paper_barrier", "paper gains, paper barrier")]

    def row(label, f):
        return f"| {label} | " + " | ".join(f(st[k]) for k, _ in cols) + " |"

    def iae(s):   # the maximum beside a mean it dwarfs
        far = s["tracking_iae_max_Ns"] > 10 * s["tracking_iae_mean_Ns"]
        return f"{s['tracking_iae_mean_Ns']:.3f}" + (f" (max {s['tracking_iae_max_Ns']:.1f})" if far else "")

    command = f"`{d['command']}`".replace(" (no options)`", "` with no options")
    return [_provenance(d, f"{command}, {d['heldout']['n']} held-out surfaces; "
                           "`benchmarks/results/tune_default.json`"), "",
            "| | " + " | ".join(h for _, h in cols) + " |", "|---|" + "---|" * len(cols),
            row("peak force max (N)", lambda s: f"{s['peak_max_N']:.3f}"),
            row("runs above 1.02 F_max", lambda s: f"{s['runs_above_1.02fmax']}"),
            row("tracking IAE mean (N s)", iae),
            row("runs outside 2 % of F_d at the end", lambda s: f"{s['unsettled_runs']}")]


def _arms_speed() -> list[str]:
    d = json.loads((RESULTS / "cpu_xeon_2core_arms.json").read_text())
    names = {"puma560": "Puma 560 (DH)", "panda": "Panda (tree)", "ur5": "UR5 (tree)"}
    lines = [_provenance(d, "`benchmarks/results/cpu_xeon_2core_arms.json`"), "",
             "| arm | joints | analytic plant (steps/s) | MJX from the same URDF (steps/s) | analytic / MJX |",
             "|---|---|---|---|---|"]
    for key, a in d["arms"].items():
        mjx = a.get("mjx_steps_per_s")
        lines.append(f"| {names.get(key, key)} | {a['n_joints']} | {_sci(a['steps_per_s'])} | "
                     f"{'-' if mjx is None else format(mjx, '.3g')} | "
                     f"{'-' if mjx is None else format(a['analytic_over_mjx'], '.0f')} |")
    return lines


def _xla(columns, targets) -> list[str]:
    """The XLA loop's summary (``python -m benchmarks``): ``columns`` ``[(heading, file, dtype)]``."""
    cols = []
    for heading, name, dtype in columns:
        d = json.loads((RESULTS / f"{name}.json").read_text())
        cols.append((heading, name, d, d["dtypes"][dtype]))
    files = {name: d for _, name, d, _ in cols}
    lines = [" ".join(_provenance(d, f"`benchmarks/results/{name}.json`")
                      + (f" ({', '.join(h for h, n, *_ in cols if n == name)})" if len(files) > 1 else "")
                      for name, d in files.items()), "",
             "| quantity | " + " | ".join(h for h, *_ in cols) + " | target |", "|---|" + "---|" * len(cols) + "---|"]

    def row(label, f, target=""):
        lines.append(f"| {label} | " + " | ".join(f(c[3]) for c in cols) + f" | {target} |")

    def batch(b):
        def cell(d):
            e = next((e for e in d["batched"] if e["batch"] == b), None)
            return "-" if e is None or "steps_per_s" not in e else _sci(e["steps_per_s"])
        return cell

    row("compile (s)", lambda d: f"{d['compile_s']:.2f}", "<= 10")
    row("single rollout (steps/s)", lambda d: _sci(d["single_steps_per_s"]), targets.get("single", ""))
    batches = sorted({e["batch"] for c in cols for e in c[3]["batched"]})
    for b in batches:
        row(f"batch {b} (steps/s)", batch(b), targets.get("batch", "") if b == batches[-1] else "")
    row("value_and_grad / forward", lambda d: f"{d['grad_plain']['ratio']:.2f}", "<= 4")
    row("value_and_grad / forward, `jax.checkpoint`", lambda d: f"{d['grad_checkpoint']['ratio']:.2f}",
        targets.get("checkpoint", ""))
    mb = lambda key: lambda d: f"{(d[key]['temp_bytes'] or 0) / 1e6:.2f}"  # noqa: E731
    row("gradient temp memory (MB)", mb("grad_plain"))
    row("gradient temp memory, `jax.checkpoint` (MB)", mb("grad_checkpoint"))
    return lines


def _arms_reproduce() -> list[str]:
    rows, provenance = [], []
    for key, label in (("panda", "Panda (7)"), ("ur5", "UR5 (6)")):
        d = json.loads((RESULTS / f"reproduce_simulation_{key}.json").read_text())
        provenance.append(_provenance(d, f"`benchmarks/results/reproduce_simulation_{key}.json`"))
        for ctrl, name in (("impedance", "impedance"), ("fcscc", "FCSCC"), ("fcscc_ndob", "NDOB-FCSCC")):
            r = d["runs"][ctrl]
            settle = "never" if r["settling_time_s"] is None else f"{r['settling_time_s']:.3f}"
            rows.append(f"| {label} | {name} | {r['peak_force_N']:.4f} | {r['final_force_N']:.4f} | {settle} | "
                        f"{r['max_tangential_drift_m']:.4f} |")
    return [" ".join(provenance), "",
            "| arm | controller | peak F (N) | final F (N) | settling 2 % (s) | tangential drift (m) |",
            "|---|---|---|---|---|---|", *rows]


#: name -> the block's lines, from results files alone
def _safety() -> list[str]:
    from .safety_runs import render_lines

    return render_lines()


def _compare(problem: str, budget: float) -> list[str]:
    from .tuning_compare import render_lines

    return render_lines(problem, budget)


def _first_minutes(which: str) -> list[str]:
    from . import first_minutes

    return first_minutes.render_setup() if which == "setup" else first_minutes.render_engine()


def _suite_times() -> list[str]:
    """The default test suite's time, run by run (``suite_times.json``: recorded from each run's log)."""
    f = "suite_times.json"
    d = _load(f)
    rows = [f"{d['what']}; `benchmarks/results/{f}`.", "",
            "| date | commit | how | total (s) | the tests (s) | passed | skipped | machine |",
            "|---|---|---|---|---|---|---|---|"]
    for r in d["runs"]:
        rows.append(f"| {r['date']} | {r['commit']} | {r['how']} | {r['total_s']} | {r['tests_s']} | {r['passed']} | "
                    f"{r['skipped']} | {r['machine']} |")
    return rows


def _realtime_example() -> list[str]:
    from .realtime_example import render_lines

    return render_lines()


def _montecarlo_memory() -> list[str]:
    from .montecarlo_memory import render_lines

    return render_lines()


TABLES = {
    "safety": _safety,
    "realtime-mujoco": _realtime_example,
    "montecarlo-memory": _montecarlo_memory,
    "suite-times": _suite_times,
    "first-minutes-setup": lambda: _first_minutes("setup"),
    "first-minutes-engine": lambda: _first_minutes("engine"),
    "reproduce-simulation": lambda: _reproduce("simulation"),
    "reproduce-experiment": lambda: _reproduce("experiment"),
    "robust-inside": lambda: _robust("inside"),
    "robust-outside": lambda: _robust("outside"),
    "robust-loop": lambda: _robust("loop"),
    "robust-arms": lambda: _robust("arms"),
    "delay-stability": _delay_stability,
    "mjx-paper": lambda: _mjx("paper"),
    "arms-mjx": _arms_mjx,
    "mjx-robust": lambda: _mjx("robust"),
    "gpu-h200": _gpu,
    "latency-limits": _latency_limits,
    "latency-limits-xeon16": lambda: _latency_limits("cpu_xeon16_gpuhost_latency_limits.json"),
    "readme-results": _readme_results,
    "fused-cpu": _fused_cpu,
    "fused-grad-cpu": _fused_grad_cpu,
    "latency-c": _latency_c,
    "latency-xeon": lambda: _xeon_latency("latency"),
    "paced-xeon": lambda: _xeon_latency("paced"),
    "paced-spin-xeon": lambda: _xeon_latency("paced-spin"),
    "tune-default": _tune_default,
    "compare-default-180": lambda: _compare("default", 180),
    "compare-robust-180": lambda: _compare("robust", 180),
    "compare-schedule-180": lambda: _compare("schedule", 180),
    "robust-tuned": lambda: _robust("tuned"),
    "arms-speed": _arms_speed,
    "arms-reproduce": _arms_reproduce,
    "xla-cpu": lambda: _xla([("float64", "cpu_xeon_2core", "float64"), ("float32", "cpu_xeon_2core", "float32")],
                            {"single": ">= 1e5", "batch": ">= 2e6"}),
    "xla-gpu-h100": lambda: _xla([("float64 (einsum)", "gpu_h100_f64_einsum", "float64"),
                                  ("float32", "gpu_h100_f32", "float32")],
                                 {"batch": ">= 1e9 (float32)", "checkpoint": "<= 4"}),
}


def blocks(text: str):
    """``(name, first line index, end line index)`` of every generated block of a page."""
    lines = text.split("\n")
    out, i = [], 0
    while i < len(lines):
        m = BEGIN.match(lines[i])
        if m:
            try:
                j = lines.index(END, i + 1)
            except ValueError:
                raise ValueError(f"the block {m['name']!r} opened at line {i + 1} has no {END!r}") from None
            if m["name"] not in TABLES:
                raise ValueError(f"line {i + 1}: no table named {m['name']!r} (known: {', '.join(TABLES)})")
            out.append((m["name"], i, j))
            i = j
        i += 1
    return out


def render_page(text: str) -> str:
    """The page with every generated block rewritten from its results files."""
    lines = text.split("\n")
    for name, i, j in reversed(blocks(text)):
        lines[i + 1:j] = TABLES[name]()
    return "\n".join(lines)


def pages():
    """The pages with generated blocks: the front page and ``docs/``."""
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


def check() -> list[str]:
    """The blocks that differ from what their results files give (``page: name``)."""
    stale = []
    for page in pages():
        lines = page.read_text().split("\n")
        for name, i, j in blocks("\n".join(lines)):
            if lines[i + 1:j] != TABLES[name]():
                stale.append(f"{page.relative_to(ROOT)}: {name}")
    return stale


#: a number with a unit of time, force, memory or rate: what a measured figure in prose looks like
_MEASURED = re.compile(r"\b\d+(\.\d+)?\s?(us|ms|s|N s|N|GiB|MB|steps/s)\b")
#: what ties a paragraph's figures to a run: a results file, a generated table, or the test that measures them
_SOURCE = re.compile(r"benchmarks/results|\btables?\b|tests/test_\w+\.py")
#: the comment that says a paragraph's numbers are values given (a scenario's constants, a stated limit)
#: or computed from them, not measured: ``<!-- stated -->`` on the line above it, or inside it (a bullet)
STATED = "<!-- stated -->"


def _unbacked(text: str) -> bool:
    """``text`` holds a measured-looking figure and names no source for it, nor says it is stated."""
    return bool(_MEASURED.search(text)) and not _SOURCE.search(text) and STATED not in text


def unbacked_prose() -> list[tuple[str, int, str]]:
    """``(page, line, first words)`` of each paragraph outside the generated blocks and code that holds a
    measured-looking number (:data:`_MEASURED`) but names no source (:data:`_SOURCE`: a results file in
    ``benchmarks/results``, a table, a test), is not the caption of the generated table that follows it,
    and is not marked :data:`STATED`: the figures in prose that a reader cannot trace to a run (the
    changelog, history by design, left out). ``tests/test_docs.py`` asserts the list is empty."""
    out = []
    for page in pages():
        if page.name == "changelog.md":
            continue
        lines = page.read_text().split("\n") + [""]
        inside, para, start, stated = False, [], 0, False
        for i, line in enumerate(lines, 1):
            if line.startswith("```"):
                inside = not inside
            elif BEGIN.match(line):
                inside = True
            elif line == END:
                inside = False
                continue
            if inside or line.strip() == "" or line.startswith(("#", "![", "<!--")):   # not prose
                text = " ".join(para)
                if para and not stated and _unbacked(text) and not BEGIN.match(   # a caption: its table is the source
                        next((x for x in lines[i - 1:] if x.strip()), "")):
                    out.append((str(page.relative_to(ROOT)), start, text[:100]))
                if para or line.strip():
                    stated = line.strip() == STATED
                para = []
                continue
            if para and line.startswith(("* ", "- ")) and not stated:   # each bullet is a paragraph of its own
                text = " ".join(para)
                if _unbacked(text):
                    out.append((str(page.relative_to(ROOT)), start, text[:100]))
                para = []
            if not para:
                start = i
            para.append(line)
    return out


def _paragraph_at(lines: list[str], i: int, step: int) -> str:
    """The text of the paragraph next to line ``i`` in the direction ``step`` (+1 after, -1 before)."""
    j = i + step
    while 0 <= j < len(lines) and (not lines[j].strip() or lines[j].startswith("![")):   # a figure beside
        j += step
    out = []
    while 0 <= j < len(lines) and lines[j].strip() and not lines[j].startswith("!["):
        out.append(lines[j])
        j += step
    return " ".join(out)


def unbacked_images() -> list[tuple[str, int, str]]:
    """``(page, line, image)`` of each image of the docs that names no results file (``benchmarks/results``)
    in its own line, its caption (the paragraph after it) or the paragraph before it, and does not follow
    the generated table of its run: every plot should say which run it shows. ``tests/test_docs.py``
    asserts the list is empty."""
    out = []
    for page in pages():
        lines = page.read_text().split("\n")
        for i, line in enumerate(lines):
            before = _paragraph_at(lines, i, -1)
            if line.startswith("![") and not before.startswith(END) and not any("benchmarks/results" in t for t in (
                    line, _paragraph_at(lines, i, 1), before)):
                out.append((str(page.relative_to(ROOT)), i + 1, line[:100]))
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cmd = argv[0] if argv else "check"
    if cmd == "prose":
        found, images = unbacked_prose(), unbacked_images()
        for page, line, text in found + images:
            print(f"{page}:{line}: {text}")
        print(f"{len(found)} paragraphs, {len(images)} images", file=sys.stderr)
        return 0
    if cmd == "list":
        for page in pages():
            for name, _, _ in blocks(page.read_text()):
                print(f"{name:24s} {page.relative_to(ROOT)}")
        return 0
    if cmd == "update":
        for page in pages():
            text = page.read_text()
            new = render_page(text)
            if new != text:
                page.write_text(new)
                print(f"updated {page.relative_to(ROOT)}")
        return 0
    if cmd == "check":
        stale = check()
        for s in stale:
            print(f"stale: {s} (python -m benchmarks.doc_tables update)")
        return 1 if stale else 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
