"""The first minutes of a new user, measured: the README's set-up commands on a fresh clone, ``fccbf-jax
reproduce`` the first and the second time, and ``fj.rollout``'s default engine against XLA's loop.

    python -m benchmarks.first_minutes setup      # fresh clone + venv: install, reproduce twice (minutes)
    python -m benchmarks.first_minutes engine     # the sec. V rollout: the default engine vs XLA's loop
    python -m benchmarks.first_minutes reproduce  # results/reproduce_{simulation,experiment}.json, empty cache

Each writes ``benchmarks/results/first_minutes_*.json`` (or the reproduce files) with the machine, the date
and the commit; ``docs/getting_started.md`` and ``docs/performance.md`` show them through
``python -m benchmarks.doc_tables``. A benchmark measures and reports; it asserts no time.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def _commit() -> str:
    def git(*a):
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()

    rev = git("rev-parse", "--short", "HEAD") or "unknown"
    return rev + ("+changes" if git("status", "--porcelain", "--untracked-files=no") else "")


def _machine() -> dict:
    from fccbf_jax.apps.reproduce import _machine as machine

    return machine()


def _write(name: str, doc: dict) -> Path:
    path = RESULTS / name
    doc = {**doc, "commit": _commit(), "date": time.strftime("%Y-%m-%d"), "machine": _machine()}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path.relative_to(ROOT)}")
    return path


def _timed(cmd, env, cwd) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed ({res.returncode}):\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}")
    return dt


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def setup(args) -> None:
    """The README's first command on a fresh clone of HEAD in a fresh venv (pip's cache as it is, then
    empty with ``--cold``), and ``fccbf-jax reproduce`` a second time; optionally the test extras."""
    work = Path(tempfile.mkdtemp(prefix="fccbf-first-"))
    try:
        clone = work / "fccbf-jax"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
        env["FCCBF_CACHE_DIR"] = str(work / "cache")             # an empty build and program cache
        rows = {}
        for label, extra in (("warm", []), ("cold", ["--no-cache-dir"])) if args.cold else (("warm", []),):
            venv = work / f"venv-{label}"
            t_venv = _timed([sys.executable, "-m", "venv", str(venv)], env, clone)
            py = venv / "bin" / "python"
            run_env = {**env, "PATH": f"{venv / 'bin'}:{env['PATH']}"}
            t_install = _timed([str(py), "-m", "pip", "install", "-q", *extra, "-e", "."], run_env, clone)
            shutil.rmtree(work / "cache", ignore_errors=True)
            t_first = _timed([str(venv / "bin" / "fccbf-jax"), "reproduce", "--out", str(work / f"r1-{label}")],
                             run_env, clone)
            t_second = _timed([str(venv / "bin" / "fccbf-jax"), "reproduce", "--out", str(work / f"r2-{label}")],
                              run_env, clone)
            same = _sha(work / f"r1-{label}" / "summary.json") == _sha(work / f"r2-{label}" / "summary.json")
            row = {"venv_s": t_venv, "install_s": t_install, "reproduce_first_s": t_first,
                   "reproduce_second_s": t_second, "first_command_s": t_venv + t_install + t_first,
                   "summary_sha256": _sha(work / f"r1-{label}" / "summary.json"), "second_summary_same": same,
                   "pip_cache": "empty (--no-cache-dir)" if extra else "warm"}
            if args.test_extras:
                row["test_extras_install_s"] = _timed([str(py), "-m", "pip", "install", "-q", *extra, "-e", ".[test]"],
                                                      run_env, clone)
            rows[label] = row
            print(label, json.dumps(row, indent=1))
        ref = RESULTS / "reproduce_simulation_summary.json"
        doc = {"command": "python3 -m venv .venv && . .venv/bin/activate && pip install -e . && fccbf-jax reproduce",
               "runs": rows,
               "summary_equals_committed": (rows["warm"]["summary_sha256"] == _sha(ref)) if ref.exists() else None}
        _write("first_minutes_setup.json", doc)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def reproduce(args) -> None:
    """``fccbf-jax reproduce --scenario all`` with an empty cache: the reproduce results files."""
    work = Path(tempfile.mkdtemp(prefix="fccbf-repro-"))
    try:
        env = {**os.environ, "FCCBF_CACHE_DIR": str(work / "cache")}
        t = _timed([sys.executable, "-m", "fccbf_jax", "reproduce", "--scenario", "all", "--out", str(work / "out")],
                   env, ROOT)
        for name in ("simulation", "experiment"):
            m = json.loads((work / "out" / name / "metrics.json").read_text())
            m.update(command="fccbf-jax reproduce --scenario all", wall_s_both_scenarios=t)
            _write(f"reproduce_{name}.json", {k: v for k, v in m.items() if k != "machine"})
        shutil.copyfile(work / "out" / "simulation" / "summary.json", RESULTS / "reproduce_simulation_summary.json")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def engine(args) -> None:
    """The sec. V NDOB-FCSCC rollout (3000 steps), in one process: ``fj.rollout_jit`` with its defaults
    against ``engine="vmap"`` (XLA's loop): first call (build or compile, then run), the best of ``--repeat``
    runs after, and the largest difference of each trajectory field."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import fccbf_jax as fj

    sc = fj.paper_scenario("simulation")
    key = "fcscc_ndob"
    cfg, p = fj.CONTROLLERS[key], sc.params[key]
    call = (sc.robot, p, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0)
    out, trajs, runs = {}, {}, {}
    for label, kw in (("vmap", {"engine": "vmap"}), ("default", {})):
        runs[label] = lambda kw=kw: jax.block_until_ready(fj.rollout_jit(*call, config=cfg, steps=sc.steps,
                                                                           dt=sc.dt, **kw))
        t0 = time.perf_counter()
        tr = runs[label]()
        name, why = fj.choose_engine(kw.get("engine", "auto"), config=cfg)
        out[label] = {"engine": name, "reason": why, "first_call_s": time.perf_counter() - t0}
        trajs[label] = jax.tree_util.tree_map(np.asarray, tr)
    best = {label: float("inf") for label in runs}
    for _ in range(args.repeat):              # alternated, so that a slow spell of the machine hits both
        for label, run in runs.items():
            t0 = time.perf_counter()
            run()
            best[label] = min(best[label], time.perf_counter() - t0)
    for label in runs:
        out[label].update(best_s=best[label], steps_per_s=sc.steps / best[label])
        print(label, out[label])
    diffs = {}
    for f in fj.Trajectory._fields:
        a, b = getattr(trajs["default"], f), getattr(trajs["vmap"], f)
        if a is None or b.dtype.kind != "f":
            continue
        d = float(np.max(np.abs(a - b)))
        diffs[f] = {"max_abs": d, "max_rel": d / max(float(np.max(np.abs(b))), 1e-300)}
    doc = {"rollout": "sec. V NDOB-FCSCC, Puma 560, 3000 steps, float64, fj.rollout_jit (arm and gains traced)",
           "repeat": args.repeat, "runs": out, "speedup": out["default"]["steps_per_s"] / out["vmap"]["steps_per_s"],
           "difference_vs_vmap": diffs,
           "status_equal": bool(np.array_equal(trajs["default"].status, trajs["vmap"].status))}
    print(json.dumps({k: doc[k] for k in ("speedup", "status_equal")}))
    _write("first_minutes_engine.json", doc)


def render_setup() -> list[str]:
    """The set-up table (results/first_minutes_setup.json)."""
    d = json.loads((RESULTS / "first_minutes_setup.json").read_text())
    m = d["machine"]
    lines = [f"{m['cpu']}, {m['cores']} cores, jax {m['jax']}; commit {d['commit']}, {d['date']}; "
             "`benchmarks/results/first_minutes_setup.json` (`python -m benchmarks.first_minutes setup`), "
             "a fresh clone and venv, an empty build cache:", "",
             "| pip's cache | venv + `pip install -e .` (s) | `fccbf-jax reproduce`, first (s) | the first command in all (s) "
             "| `fccbf-jax reproduce`, second (s) | `pip install -e \".[test]\"` after (s) |", "|---|---|---|---|---|---|"]
    for r in d["runs"].values():
        extras = r.get("test_extras_install_s")
        lines.append(f"| {r['pip_cache']} | {r['venv_s'] + r['install_s']:.1f} | {r['reproduce_first_s']:.1f} | "
                     f"{r['first_command_s']:.1f} | {r['reproduce_second_s']:.1f} | "
                     f"{'-' if extras is None else format(extras, '.1f')} |")
    same = d.get("summary_equals_committed")
    lines += ["", f"`summary.json` byte for byte equal to the committed one "
              f"(`benchmarks/results/reproduce_simulation_summary.json`): {'yes' if same else 'no' if same is False else '-'}; "
              f"the second run's equal to the first's: {'yes' if all(r['second_summary_same'] for r in d['runs'].values()) else 'no'}."]
    return lines


def render_engine() -> list[str]:
    d = json.loads((RESULTS / "first_minutes_engine.json").read_text())
    m, r = d["machine"], d["runs"]
    worst = {f: v["max_abs"] for f, v in d["difference_vs_vmap"].items()}
    state = max(worst[f] for f in ("q", "qd", "pose", "force_normal", "force_used_normal", "h"))
    return [f"{m['cpu']}, {m['cores']} cores, jax {m['jax']}; commit {d['commit']}, {d['date']}; "
            "`benchmarks/results/first_minutes_engine.json` (`python -m benchmarks.first_minutes engine`), "
            f"{d['rollout']}, best of {d['repeat']}:", "",
            "| `fj.rollout_jit` | engine | first call (s) | steps/s after |", "|---|---|---|---|",
            f"| `engine=\"vmap\"` (XLA's loop) | {r['vmap']['engine']} | {r['vmap']['first_call_s']:.1f} | "
            f"{r['vmap']['steps_per_s']:.3g} |",
            f"| defaults (`engine=\"auto\"`) | {r['default']['engine']} | {r['default']['first_call_s']:.1f} | "
            f"{r['default']['steps_per_s']:.3g} |", "",
            f"The default is {d['speedup']:.1f}x XLA's loop. Its trajectory against XLA's: joint state, pose, "
            f"forces and barrier to {state:.1e} at most; the torque to {worst['gamma']:.1e} N m "
            f"({d['difference_vs_vmap']['gamma']['max_rel']:.1e} of its largest value, at the Puma's wrist "
            f"singularity, where the controller's J^-1 amplifies rounding); status bits "
            f"{'equal' if d['status_equal'] else 'different'}."]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.first_minutes", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("setup")
    s.add_argument("--cold", action="store_true", help="also with pip's cache off (downloads every wheel)")
    s.add_argument("--test-extras", action="store_true", help="then time pip install -e '.[test]'")
    s.set_defaults(func=setup)
    e = sub.add_parser("engine")
    e.add_argument("--repeat", type=int, default=20)
    e.set_defaults(func=engine)
    r = sub.add_parser("reproduce")
    r.set_defaults(func=reproduce)
    args = p.parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
